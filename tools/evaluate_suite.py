"""Fly a checkpoint over a suite of cities it never trained on: one table (greedy and sampled flights, the
classical sweep with the 2-opt order, the lower bound, RL / sweep) in suite.md, suite.csv and suite.json.

    python tools/evaluate_suite.py --checkpoint checkpoints/generalist.pt --cities cities/heldout cities/eval \
        cities/paper60.json cities/geojson/sample_district.json --out runs/suite

See `taichi_city/rl/suite.py` for what is flown and the pass rule. Errors print one line and exit 2.
"""

import sys

from taichi_city.rl.suite import main

if __name__ == "__main__":
    sys.exit(main())
