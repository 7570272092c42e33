#!/usr/bin/env python3
"""The evaluation seed `robocluster reproduce` uses for task set S at battery B Wh with run seed
SEED: derive_seed(derive_seed(SEED, S), bits(B)) (host-trainer/src/reproduce.rs, eval_seed), so
that `robocluster evaluate --seed` meets the same missions.

Usage: scripts/eval_seed.py SEED SET BATTERY_WH

It mirrors shared/src/rng.rs (splitmix64, derive_seed). Checked: `evaluate --method market --set 1
--missions 1000 --seed $(scripts/eval_seed.py 0 1 325)` fails 61.1 %, the reproduction's Market
row for set 1.
"""
import struct,sys
M=(1<<64)-1
def sm(s):
    s=(s+0x9E3779B97F4A7C15)&M; z=s
    z=((z^(z>>30))*0xBF58476D1CE4E5B9)&M
    z=((z^(z>>27))*0x94D049BB133111EB)&M
    return z^(z>>31)
def derive(seed,i): return sm(seed ^ ((i*0xD1B54A32D192ED03)&M))
seed=int(sys.argv[1]); st=int(sys.argv[2]); wh=float(sys.argv[3])
bits=struct.unpack('<Q',struct.pack('<d',wh))[0]
print(derive(derive(seed,st),bits))
