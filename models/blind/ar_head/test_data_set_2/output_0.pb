
B	mode_probJ(¡EN>ÚÏE>Úç> ß=Î:ˆ=¶p†=To„=Sq=’2=†6í<