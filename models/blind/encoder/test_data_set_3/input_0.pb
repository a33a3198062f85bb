BspeedJ0
	DAÃ·BAËWCA2ðDAåwFA!žFAlGAIAÑRJA¡ÏKA‚ôLA¹µMA