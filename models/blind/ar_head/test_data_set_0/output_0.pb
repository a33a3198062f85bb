
B	mode_probJ(ß†É>ilf>¡>Ù=	Õ=íi=XÖê<ç¢»<^Ô’<v}<5C<