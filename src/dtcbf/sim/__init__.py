"""Running filters: closed loops (:mod:`~dtcbf.sim.simulation`), batches of them
(:mod:`~dtcbf.sim.batch`), parameter sweeps (:mod:`~dtcbf.sim.sweeps`), their throughput
(:mod:`~dtcbf.sim.throughput`) and sending work to other processes
(:mod:`~dtcbf.sim.portable`)."""

from __future__ import annotations

from .._lazy import lazy_exports

TYPE_CHECKING = False

if TYPE_CHECKING:  # pragma: no cover
    from .batch import BatchInterrupted, simulate_batch
    from .portable import check_picklable
    from .simulation import SimulationInterrupted, Trajectory, simulate
    from .sweeps import SweepResult, sweep

__getattr__, __dir__ = lazy_exports(__name__, __file__)
