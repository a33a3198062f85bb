
B	mode_probJ(Md`>W‚G>G{>a˜í=Çi±=x8„=i¯#=;Ì=‚†=?a°<