
B	mode_probJ(г}B>\E>rs
> Ьп=;Ѕм=FР=ДK=]F=8Т	=ЋШЁ<