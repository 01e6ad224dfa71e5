"""A cart-pole whose cart limit and pole-angle limit cannot both be kept: say which may give.

The cart starts at 2.5 m/s towards the end of its track (p <= 1 m) while an LQR brings it back
to p = 0.5 m with the pole upright (|theta| <= 0.2 rad), |F| <= 6 N. Braking for the cart tips
the pole forwards, so the two second-order CBFs (on p alone and on theta alone) conflict on
the way. Four filters:

* both hard, one priority: the least-violation policy holds what it can of both;
* angle first (``priority=1`` on the angle limits): the cart limit gives way;
* cart first (``priority=1`` on the cart limit): the angle limit gives way -- the pole falls;
* soft cart limit (``soft=1e3``, an exact l1 penalty), hard angle: every step feasible.

Run: python examples/cart_pole.py
"""

import math

import numpy as np

import dtcbf

T = 0.02  # [s]
M, MP, L, G = 1.0, 0.1, 0.5, 9.81  # cart and pole mass [kg], pole half-length [m], gravity


def step(x, u, k):  # explicit Euler of the classic cart-pole (Barto, Sutton and Anderson)
    p, v, th, w = x[0], x[1], x[2], x[3]
    s, c = math.sin(th), math.cos(th)
    tmp = (u[0] + MP * L * w * w * s) / (M + MP)
    thdd = (G * s - c * tmp) / (L * (4.0 / 3.0 - MP * c * c / (M + MP)))
    pdd = tmp - MP * L * thdd * c / (M + MP)
    return np.array([p + T * v, v + T * pdd, th + T * w, w + T * thdd])


system = dtcbf.DiscreteSystem(step, nx=4, nu=1, dt=T, name="cart-pole")
K = np.array([[-2.84, -4.27, -40.5, -10.15]])  # discrete LQR of the upright pole
GOAL = np.array([0.5, 0.0, 0.0, 0.0])
X0 = np.array([0.0, 2.5, 0.0, 0.0])
STEPS = 300


def lqr(k, x):
    return -K @ (x - GOAL)


def make_filter(cart_priority=0, angle_priority=0, cart_soft=None):
    cart = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="cart"), gammas=(0.2, 0.2),
                              soft=cart_soft, priority=cart_priority)  # fmt: skip
    angle = [
        dtcbf.HighOrderCBF(h, gammas=(0.3, 0.3), priority=angle_priority)
        for h in (dtcbf.upper_limit(2, 0.2, name="angle_max"),
                  dtcbf.lower_limit(2, -0.2, name="angle_min"))
    ]  # fmt: skip
    return dtcbf.SafetyFilter(system, [cart, *angle], u_min=[-6.0], u_max=[6.0])


CASES = {
    "unfiltered": None,
    "both hard, one priority": {},
    "angle first (priority)": {"angle_priority": 1},
    "cart first (priority)": {"cart_priority": 1},
    "soft cart (rho=1e3), hard angle": {"cart_soft": 1e3},
}


def run(case):
    kw = CASES[case]
    flt = None if kw is None else make_filter(**kw)
    return dtcbf.simulate(system, flt, X0, steps=STEPS, nominal=lqr,
                          barriers=[dtcbf.upper_limit(0, 1.0, name="cart")])  # fmt: skip


def summary(tr):
    gave = [name for step_rows in tr.gave_way if step_rows for name in step_rows.split(", ")]
    counts = {n: gave.count(n) for n in sorted(set(gave))}
    return {
        "infeasible steps": int((~tr.feasible).sum()),
        "max p [m] (limit 1)": float(tr.x[:, 0].max()),
        "max |theta| [rad] (limit 0.2)": float(np.abs(tr.x[:, 2]).max()),
        "final p [m]": float(tr.x[-1, 0]),
        "gave way (steps)": counts,
    }


if __name__ == "__main__":
    for case in CASES:
        s = summary(run(case))
        print(f"{case:33s} infeasible {s['infeasible steps']:3d}   max p {s['max p [m] (limit 1)']:7.3f}"
              f"   max |theta| {s['max |theta| [rad] (limit 0.2)']:6.3f}   final p "
              f"{s['final p [m]']:7.3f}   gave way {s['gave way (steps)'] or '-'}")  # fmt: skip
