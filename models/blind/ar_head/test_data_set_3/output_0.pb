
B	mode_probJ(zÛ–>PØR>JX6>#5ã=^CU=ú°"=õ=Õ‡z<ä¢q<„Œ=<