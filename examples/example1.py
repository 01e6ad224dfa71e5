"""The paper's Example 1: an output of relative degree 2 needs a second-order DT-CBF.

Run: python examples/example1.py
"""

import numpy as np

import dtcbf

# x_{k+1} = A x_k + B u_k with y = x1: C B = 0 and C A B = a12 b != 0 (relative degree 2).
A = np.array([[1.0, 0.1], [0.0, 0.98]])
B = np.array([[0.0], [0.1]])
system = dtcbf.LinearSystem(A, B, dt=0.1)
h = dtcbf.upper_limit(0, 1.0, name="M-y")  # safe set: y <= M = 1

# A first-order DT-CBF (Definition 5) cannot act on y: the library says so.
try:
    dtcbf.SafetyFilter(system, [dtcbf.HighOrderCBF(h, gammas=(0.3,))]).solve([0.0, 0.0], [1.0])
except dtcbf.RelativeDegreeError as err:
    print("first order:", err)

# The second-order DT-CBF of eq. (20) with input bounds, problem (19).
cbf = dtcbf.HighOrderCBF(h, gammas=(0.3, 0.2))
flt = dtcbf.SafetyFilter(system, [cbf], u_min=[-2.0], u_max=[2.0])
traj = dtcbf.simulate(
    system, flt, [0.0, 0.0], steps=300, nominal=lambda k, x: 4.0 * (1.5 - x[:1]) - 3.0 * x[1:]
)
print(f"max y = {traj.x[:, 0].max():.6f} (limit 1.0); all steps feasible: {traj.feasible.all()}")
