"""How a planar scenario is executed in 3D unless it says otherwise: the block every
bundled planar scenario (and ``needlesim planar-random``'s) carries after its
[planar] table. Reed et al. (IEEE RAM 2011): the estimator and controller every
millimetre of insertion, a replan every centimetre, the plan's bevel held by the
plane controller; here the Kallem-Cowan law fed by the EKF (0.4 mm image noise is
too much for the high-gain observer), and the uncertainty ``needlesim compare``
draws: 20 % curvature error, a 2 mm / 0.1 rad out-of-plane start, 0.1 rad of roll."""

EXECUTION_TOML = """\
# Execution in 3D: the EKF-fed Kallem-Cowan law holds the plane about the plan's bevel,
# a measurement every millimetre (1 Hz at 1 mm/s), a replan every 10 mm.
[controller]
type = "kallem_cowan"
kappa_nominal = 20.0   # what the planner and the controller assume, 1/m
poles = [-60.0, -60.0, -60.0]

[observer]
type = "ekf"
ekf_position_std = 4e-4

[measurement]
type = "position"
mode = "sampled"
rate = 1.0
noise = 4e-4

[planning]
planner = "rrt"
replan_interval = 0.01
duty_cycling = "flip"   # duty cycles as alternating bevels: the plane controller acts throughout

# What `needlesim compare` varies per run (a random sign each).
[uncertainty]
kappa_error = 0.2
x0 = 0.002
beta0 = 0.1
gamma0 = 0.1
"""
