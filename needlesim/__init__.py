"""needlesim: MuJoCo-based 3D simulation of image-guided bevel-tip needle steering.

SI units throughout: lengths in m, angles in rad, curvature in 1/m. Where the
closed loop is parametrised by insertion length l (as in Kallem and Cowan),
rates are per metre of insertion (e.g. the spin input u in rad/m).
"""

__version__ = "0.1.0"
