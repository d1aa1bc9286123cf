"""The arm behind the stand-in ur_rtde modules: it follows the servoJ command one period
late, exactly (no dynamics), on a controller clock that starts at 100 s; every call the
script makes is kept and written to ./fake_ur_rtde_calls.json when it disconnects."""

import json

CALLS = {"receive": None, "control": None, "moveJ": [], "servoJ": [], "servoStop": [], "stopScript": 0}


class Arm:
    def __init__(self):
        self.rate = 125.0
        self.timestamp = 100.0
        self.commanded = None
        self.actual = [0.0] * 6
        self.velocity = [0.0] * 6

    def step(self):
        """One controller period: the arm reaches the command of the period before."""
        if self.commanded is not None:
            self.velocity = [(c - a) * self.rate for c, a in zip(self.commanded, self.actual, strict=True)]
            self.actual = list(self.commanded)
        self.timestamp += 1.0 / self.rate


ARM = Arm()


def save():
    with open("fake_ur_rtde_calls.json", "w") as f:
        json.dump(CALLS, f)
