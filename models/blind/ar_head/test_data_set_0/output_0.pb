
B	mode_probJ(óž–>VY>Î“¶=A‘=É=†=qZ=+¬B=P~=<=