
B	mode_probJ(иќђ>ПTA>~ЫШ=BјЊ=(¶u=Иy`={1M=7 G=xЄ=Є=