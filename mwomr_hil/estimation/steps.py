"""When a step's early estimate can go out (pure): the bookkeeping of the estimator plug-ins'
contract (``update`` returns a step's estimate once the samples it needs of that stamp are
all in; ``end_of_step`` is the fallback when one was lost). Used by the odometry estimator
(:mod:`mwomr_hil.estimation.odometry`) and the EKF plug-in
(:class:`~mwomr_hil.estimation.pluggable.EkfPlugin`)."""

from __future__ import annotations

__all__ = ["StepSamples"]


class StepSamples:
    """Which of the needed samples (bits of ``need``: e.g. 1 encoders, 2 IMU) are in, per
    stamp."""

    #: stamps kept whose step never completed (a lost sample); beyond it all are forgotten
    KEEP = 16

    def __init__(self, need: int) -> None:
        self.need = int(need)
        self._have: dict[int, int] = {}

    def clear(self) -> None:
        self._have.clear()

    def add(self, t_ns: int, bit: int) -> bool:
        """Sample kind ``bit`` of stamp ``t_ns`` is in; True once every needed kind of that
        stamp is (the older stamps are then forgotten: their steps are over)."""
        have = self._have.get(t_ns, 0) | bit
        if have == self.need:
            self._have.clear()
            return True
        if len(self._have) > self.KEEP:
            self._have.clear()
        self._have[t_ns] = have
        return False
