
B	mode_probJ(N7?9î¬>voã=q¾„<Î><ÈÓ“;¸¸b;ƒ…G;”ù:Fy: