
B	mode_probJ(rô»=Åˆ=…=}\=ñ«U=w“S=¬ S=¨:L=Y-J=àmD=