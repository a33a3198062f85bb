
B	mode_probJ(žQ»>Šå=x~ä= ‰=žZz=ûªL=ÜC3=	Q0=LB	==šâ<