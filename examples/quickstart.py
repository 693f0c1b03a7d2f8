"""needlesim from Python: load, change, simulate, read, sweep, save.

Run it from anywhere once needlesim is installed (no environment variable needed):
    python examples/quickstart.py
"""

import needlesim
from needlesim.sweeps import Uniform

# A bundled scenario (see needlesim.list_scenarios()), with Python-value overrides.
s = needlesim.load("paper_adaptive", controller={"adaptation_gain": 500.0})
r = needlesim.simulate(s)
print(r.summary.stopped_reason, r.summary.settle_length, r.summary.final_kappa_hat)
print("final x:", r["x"][-1], r.units["x"])

# The same needle in a MuJoCo scene with obstacles, imaged by two cameras.
scene = needlesim.load("obstacles_offplane").replace(seed=7)
rs = needlesim.simulate(scene)
print(rs.summary.stopped_reason, "clearance", rs.summary.min_clearance, "m")

# Monte Carlo: row i of the table is needlesim.simulate of run i.
sw = needlesim.sweep(s, {"needle.kappa": Uniform(4.0, 8.0)}, runs=20)
print("settle lengths (m):", sw.table["settle_length"][:4])  # or sw.table.to_pandas()
print("success rate", sw.aggregates["success_rate"], "of", sw.aggregates["runs"], "runs")

r.save("out/quickstart")  # trajectory.csv and summary.json, as `needlesim run` writes
