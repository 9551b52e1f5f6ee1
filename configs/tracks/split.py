"""Which race tracks train the multi-track models and which stay out of all training, tuning
and checkpoint selection.

TRAIN: 10 race tracks of different scenery (sea, forest, snow, city, lava, desert, temple,
garden, highlands) and lap lengths (710-1448 m), lighthouse among them. HELD_OUT: every other
race track the game offers (jaxkart.env.race_tracks, from its own track data), 11 in pystk2
0.4.0: only evaluations ever drive them.
"""

from jaxkart import env

TRAIN = ("lighthouse", "zengarden", "snowtuxpeak", "candela_city", "fortmagma", "hacienda",
         "cocoa_temple", "sandtrack", "scotland", "abyss")
RACE_TRACKS = tuple(env.race_tracks())
HELD_OUT = tuple(t for t in RACE_TRACKS if t not in TRAIN)
EVAL_OUT = "runs/tracks/eval"  # one evaluation directory per track: runs/tracks/eval/<track>
REPORT_OUT = "results/tracks"
