
B	mode_probJ(àœm?pÂ™<
rŠ<¥5<8­è;®®;<¼l;qb;Wð
;©ß: