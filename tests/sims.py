"""Simulators outside JAX for the flights' tests (``env.name = "external:sims:..."``).

``Cart`` is a cart on a line pushed towards the origin, in plain Python and NumPy with
gymnasium's interface: observation ``(x, v)``, one action in ``[-1, 1]``, reward
``exp(-x^2)`` (in (0, 1], so EM reads it as it is), 100 steps an episode, started at a
position drawn from ``reset``'s seed. ``crashing`` is the same cart in a process that dies
(SIGKILL, as a segfaulting simulator would) at its 30th step while the file named by
``MCEM_JAX_TEST_CRASH`` exists, removing the file first: the first flight to get there dies,
and every later one runs.
"""

import os
import signal

import gymnasium as gym
import numpy as np


class Cart(gym.Env):
    def __init__(self, crash: bool = False):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.crash, self.x, self.v, self.t = crash, 0.0, 0.0, 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.v, self.t = float(self.np_random.uniform(-2, 2)), 0.0, 0
        return np.array([self.x, self.v]), {}

    def step(self, action):
        self.t += 1
        marker = os.environ.get("MCEM_JAX_TEST_CRASH")
        if self.crash and self.t == 30 and marker and os.path.exists(marker):
            os.remove(marker)
            os.kill(os.getpid(), signal.SIGKILL)
        a = float(np.clip(np.asarray(action).reshape(-1)[0], -1, 1))
        self.v = 0.9 * self.v + 0.1 * a
        self.x += 0.1 * self.v
        return np.array([self.x, self.v]), float(np.exp(-self.x ** 2)), False, self.t >= 100, {}


def crashing():
    return Cart(crash=True)


# registered at import, so "gymnasium:sims:Cart-v0" finds it in any process that imports sims
gym.register(id="Cart-v0", entry_point="sims:Cart", max_episode_steps=100)
