
B	mode_probJ(7╠G>M*>iu>ш/ё=bв╒=же =Ё!T=Ц┤!=²я=ZJЕ<