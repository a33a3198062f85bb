
B	mode_probJ(Må„>A>’u>kŸº=[µ˜=êsa=1W:=¡{)=F(=ró=