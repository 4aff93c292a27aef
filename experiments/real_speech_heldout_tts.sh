# Held-out synthetic-voice recordings for issue 31 (never used to choose anything): espeak-ng 1.51,
# festival 2.5 (voices kal_diphone, cmu_us_slt_arctic_hts, pc/lp_diphone, czech_dita) and flite 2.2
# (Debian packages); run in an empty folder: bash experiments/real_speech_heldout_tts.sh
set -e
t_en1="When I was a child, my grandmother kept bees behind the house. Every spring she opened the hives without gloves, talking to them the whole time, as if they were old friends. I was terrified, of course. But she laughed and said that bees only sting people who panic. I still think about that, whenever things get difficult."
t_en2="Okay, let me walk you through the numbers. Sales were flat in the first quarter, which nobody expected. Then, in April, everything changed: the new product launched, orders doubled, and the warehouse ran out of boxes. So the question now is simple. Do we hire more people, or do we slow down?"
t_en3="The museum opens at nine, but honestly, you should get there early. The queue for the main hall gets very long after ten, especially on weekends. Start with the paintings upstairs, then go down to the sculptures. And don't miss the small garden at the back. Most visitors never find it."
t_it="Ieri sera siamo andati a cena da un amico. Ha cucinato una pasta buonissima, con i pomodori del suo orto. Abbiamo parlato per ore, di viaggi, di lavoro, di tutto. Alla fine, era quasi mezzanotte, e nessuno voleva tornare a casa."
t_cs="Včera jsem byl na horách. Ráno bylo krásně, ale odpoledne začalo pršet. Schovali jsme se v malé chatě a pili horký čaj. Nakonec jsme šli domů až večer, úplně mokří, ale šťastní."
t_pt="Olha, eu não sei se vai dar tempo. O ônibus atrasou de novo, e a reunião começa daqui a pouco. Se eu chegar atrasado, por favor, comecem sem mim. Eu leio as notas depois, tudo bem?"
t_nl="Vorige week hebben we eindelijk de tuin opgeruimd. Het duurde de hele zaterdag. Mijn broer kwam helpen, maar hij praatte vooral over voetbal. Toch was het gezellig, en nu ziet alles er veel beter uit."
t_ru="Вчера я долго гулял по городу. Сначала зашёл в книжный магазин, потом выпил кофе у реки. Погода была прекрасная, и мне совсем не хотелось возвращаться домой."
s_en="Wait, where did you put the keys?"
s_en2="That is exactly what I told you yesterday."
s_it="Non ti preoccupare, arrivo subito."
echo "$t_en1" | text2wave -eval '(voice_kal_diphone)' -o festival_kal_en_long.wav
echo "$t_en2" | text2wave -eval '(voice_cmu_us_slt_arctic_hts)' -o festival_slt_hts_en_long.wav
echo "$t_it" | text2wave -eval '(voice_pc_diphone)' -o festival_pc_it_long.wav
echo "$t_cs" | text2wave -eval '(voice_czech_dita)' -o festival_dita_cs_long.wav
flite -voice awb -t "$t_en3" -o flite_awb_en_long.wav
flite -voice rms -t "$t_en1" -o flite_rms_en_long.wav
flite -voice slt -t "$s_en2" -o flite_slt_en_short.wav
espeak-ng -v pt-br+m4 -s 155 -a 90 -w espeak_pt_m_long.wav "$t_pt"
espeak-ng -v nl+f1 -s 145 -a 130 -w espeak_nl_f_long.wav "$t_nl"
espeak-ng -v ru+m5 -s 150 -a 70 -w espeak_ru_m_long.wav "$t_ru"
espeak-ng -v en-us+f2 -s 165 -a 110 -w espeak_en_f_short.wav "$s_en"
echo "$s_it" | text2wave -eval '(voice_lp_diphone)' -o festival_lp_it_short.wav
