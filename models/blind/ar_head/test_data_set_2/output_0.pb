
B	mode_probJ(»O*>L>TÕÖ=ìê¾=uA¯=´k=mq=JÀF=¢‰<=q=