"""RotorPy flying the paper's helix (x = 5 sin(pi t/5), y = 5 cos(pi t/5), z = 0.5 t) for 20 s
with its SE(3) controller, for a speed comparison with the rig (docs/measurements.md): prints
the wall time of Environment.run. The simulation rate [Hz] is the argument (default 1000, the
rig's plant rate; RotorPy's own default is 100). Needs `pip install rotorpy`; not part of the
test suite.

    python3 scripts/rotorpy_helix.py 1000
"""
import sys, time
import numpy as np
from rotorpy.vehicles.multirotor import Multirotor
from rotorpy.vehicles.hummingbird_params import quad_params
from rotorpy.controllers.quadrotor_control import SE3Control
from rotorpy.environments import Environment
from rotorpy.world import World

class Helix:
    def update(self, t):
        w = np.pi / 5
        s, c = np.sin(w * t), np.cos(w * t)
        x = np.array([5 * s, 5 * c, 0.5 * t])
        xd = np.array([5 * w * c, -5 * w * s, 0.5])
        xdd = np.array([-5 * w**2 * s, -5 * w**2 * c, 0.0])
        xddd = np.array([-5 * w**3 * c, 5 * w**3 * s, 0.0])
        xdddd = np.array([5 * w**4 * s, 5 * w**4 * c, 0.0])
        return {'x': x, 'x_dot': xd, 'x_ddot': xdd, 'x_dddot': xddd, 'x_ddddot': xdddd,
                'yaw': 0.0, 'yaw_dot': 0.0, 'yaw_ddot': 0.0}

rate = int(sys.argv[1]) if len(sys.argv) > 1 else 1000
x0 = {'x': np.array([0.0, 5.0, 0.0]), 'v': np.zeros(3), 'q': np.array([0, 0, 0, 1.0]),
      'w': np.zeros(3), 'wind': np.zeros(3), 'rotor_speeds': np.ones(4) * 1788.53}
env = Environment(vehicle=Multirotor(quad_params, initial_state=x0), controller=SE3Control(quad_params),
                  trajectory=Helix(), world=World({"bounds": {"extents": [-100, 100, -100, 100, -100, 100]}, "blocks": []}),
                  sim_rate=rate)
t0 = time.perf_counter()
result = env.run(t_final=20, use_mocap=False, terminate=False, plot=False, animate_bool=False, verbose=False)
wall = time.perf_counter() - t0
err = np.linalg.norm(result['state']['x'] - result['flat']['x'], axis=1)
print(f"rotorpy helix 20 s at {rate} Hz: wall {wall:.2f} s, final error {err[-1]:.3f} m")
