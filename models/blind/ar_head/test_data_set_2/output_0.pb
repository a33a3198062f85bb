
B	mode_probJ(õû>lÉo>–9y=&BE=R·=Ì6ö<‹®<E/š<a¶ƒ<	F<