"""A stand-in for ur_rtde's rtde_control: the RTDEControlInterface calls the exported
script makes, with ur_rtde 1.6's signatures, on the arm of _fake_arm."""

from _fake_arm import ARM, CALLS


class RTDEControlInterface:
    def __init__(self, hostname, frequency=-1.0, flags=0xFFFF, ur_cap_port=50002, rt_priority=0):
        CALLS["control"] = [hostname, frequency]
        ARM.rate = frequency

    def moveJ(self, q, speed=1.05, acceleration=1.4, asynchronous=False):
        CALLS["moveJ"].append([list(q), speed, acceleration])
        ARM.commanded = list(q)
        ARM.actual = list(q)
        return True

    def initPeriod(self):
        return ARM.timestamp

    def servoJ(self, q, speed, acceleration, time, lookahead_time, gain):
        CALLS["servoJ"].append(list(q))
        ARM.commanded = list(q)
        return True

    def waitPeriod(self, t_cycle_start):
        ARM.step()

    def servoStop(self, a=10.0):
        CALLS["servoStop"].append(a)
        return True

    def stopScript(self):
        CALLS["stopScript"] += 1
