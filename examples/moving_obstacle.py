"""A moving obstacle needs a time-varying barrier h(x, k).

A planar double integrator drives to a goal while a disc of radius 0.5 crosses its path. A
barrier that reads the current step from a closure is frozen during the filter's two-step
prediction: every step is reported feasible while the robot enters the disc. The
time-varying barrier ``Barrier(lambda x, k: ...)`` is evaluated at ``(x_{k+i}, k + i)`` along
the prediction and keeps the robot out.

Run: python examples/moving_obstacle.py
"""

import numpy as np

import dtcbf

T = 0.1
A = np.block([[np.eye(2), T * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
B = np.vstack([np.zeros((2, 2)), T * np.eye(2)])
system = dtcbf.LinearSystem(A, B, dt=T, name="planar double integrator")


def obstacle(x, k):  # a disc of radius 0.5 moving down the y axis at 1.5 m/s
    cy = 1.5 - 0.15 * k
    return (x[0] - 2.0) ** 2 + (x[1] - cy) ** 2 - 0.25


def to_goal(k, x):  # PD towards (4, 0)
    return np.array([1.5 * (4.0 - x[0]) - 1.5 * x[2], 1.5 * (0.0 - x[1]) - 1.5 * x[3]])


def run(barrier, nominal, engine=None):
    cbf = dtcbf.HighOrderCBF(barrier, gammas=(0.3, 0.3))
    flt = dtcbf.SafetyFilter(system, [cbf], u_min=[-4.0, -4.0], u_max=[4.0, 4.0], engine=engine)
    tr = dtcbf.simulate(system, flt, np.zeros(4), steps=60, nominal=nominal)
    truth = min(obstacle(x, k) for k, x in enumerate(tr.x))
    return int((~tr.feasible).sum()), truth


# the workaround that is silently unsafe: the barrier reads k from a closure
clock = {"k": 0}


def ticking(k, x):
    clock["k"] = k
    return to_goal(k, x)


frozen = dtcbf.Barrier(lambda x: obstacle(x, clock["k"]), name="obstacle (frozen k)")
bad, low = run(frozen, ticking, engine="host")  # (a closure reading a dict: host engine)
print(f"frozen k:     {bad} infeasible steps reported, true min h = {low:.3f}")

moving = dtcbf.Barrier(obstacle, name="obstacle")  # two parameters: time-varying
bad, low = run(moving, to_goal)
print(f"time-varying: {bad} infeasible steps reported, true min h = {low:.3f}")
