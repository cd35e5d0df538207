"""The online loop as a gymnasium environment: your policy is the predictor.

Run: python docs/examples/gym_loop.py
"""

import gymnasium
import numpy as np

import simloop.envs  # noqa: F401 - registers simloop/Prediction-v0

env = gymnasium.make(
    "simloop/Prediction-v0", stream="highway:merge,sumo:roundabout", seconds_per_scenario=20
)
observation, info = env.reset(seed=0)
rewards, cv_rewards = [], []
while True:
    # constant velocity over the last half second (rows past observation["mask"] are ignored)
    history = observation["history"]
    velocity = (history[:, -1:] - history[:, -6:-5]) / 5
    steps = np.arange(1, 41, dtype=np.float32)[None, :, None]
    observation, reward, terminated, truncated, info = env.step(history[:, -1:] + steps * velocity)
    if info["ade"] is not None:
        rewards.append(reward)
        cv_rewards.append(-info["cv_ade"])
    if info["scenario_changed"]:
        print("now in", info["scenario"])
    if terminated or truncated:
        break
env.close()
mean, cv_mean = np.mean(rewards), np.mean(cv_rewards)
print(f"mean reward {mean:.2f} (minus ADE, m), constant velocity {cv_mean:.2f}")
