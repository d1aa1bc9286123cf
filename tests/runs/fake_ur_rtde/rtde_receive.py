"""A stand-in for ur_rtde's rtde_receive: the RTDEReceiveInterface calls the exported
script makes, with ur_rtde 1.6's signatures, reading the arm of _fake_arm."""

from _fake_arm import ARM, CALLS, save


class RTDEReceiveInterface:
    def __init__(self, hostname, frequency=-1.0, variables=None, verbose=False, use_upper_range_registers=False,
                 rt_priority=0):
        CALLS["receive"] = [hostname, frequency, list(variables or [])]

    def getTimestamp(self):
        return ARM.timestamp

    def getTargetQ(self):
        return list(ARM.commanded or ARM.actual)

    def getActualQ(self):
        return list(ARM.actual)

    def getActualQd(self):
        return list(ARM.velocity)

    def getSafetyMode(self):
        return 1

    def getRobotMode(self):
        return 7

    def getRuntimeState(self):
        return 2

    def getSpeedScaling(self):
        return 1.0

    def disconnect(self):
        save()
