"""A continual-learning strategy of your own, trained through simloop like the shipped ones.

Run: python docs/examples/my_strategy.py
"""

from dataclasses import dataclass

import simloop
from dgsm.strategies import Replay


@dataclass
class RecentFirst(Replay):
    """Replay whose memory goes to the most recent past scenarios: half of it to the latest,
    a quarter to the one before, and so on."""

    name: str = "recent-first"

    def allocate(self, n_past, m_cl, weighted_ckld):
        return [max(m_cl // 2 ** (n_past - i), 1) for i in range(n_past)]


results = simloop.train(
    "highway:merge,highway:roundabout,highway:merge",
    strategy=f"{__name__}:RecentFirst",
    samples=80,
    epochs=2,
    batch_size=16,
    memory_cl=40,
    model="cv-residual",
    optimizer="adam",
    learning_rate=1e-3,
)
print("strategy", results["config"]["strategy"])
for name, ade, cv in zip(results["scenarios"], results["ade"][-1], results["cv_ade"], strict=True):
    print(f"  {name}: test ADE {ade:.2f} m after the last scenario, constant velocity {cv:.2f} m")
