
B	mode_probJ(ОsI>Ыlў=
Йъ=Tзо=5cз=&JИ=═,r=+╒d=Э▄V=t"U=