"""uav_agent/supervisor.py: the agent's health gate, without a network."""
import time

from uav_agent.supervisor import SupervisedVehicle, VehicleSupervisor


class _Vehicle:
    def __init__(self):
        self.checks = 0
        self.good = True

    def healthy(self):
        self.checks += 1
        return self.good

    def state(self):
        return [0.0] * 6


def test_one_health_check_serves_a_period_and_a_failure_ends_it():
    """The agent asks ok(n) ~4 times per UAV a period (state twice, command, step): one healthy() call
    serves HEALTH_TTL_S, a vehicle going unhealthy is seen after it, and fail() ends a held verdict at once."""
    v = _Vehicle()
    sup = VehicleSupervisor({0: v})
    assert all(sup.ok(0) for _ in range(4)) and v.checks == 1
    time.sleep(sup.HEALTH_TTL_S * 1.5)
    v.good = False
    assert not sup.ok(0) and v.checks == 2 and 0 in sup.gone
    v2 = _Vehicle()
    sup2 = VehicleSupervisor({0: v2})
    assert sup2.ok(0)
    sup2.fail(0, "state: link lost")          # a VehicleError from a call: gone now, not after the TTL
    assert not sup2.ok(0)
    sup2.close()
    sup.close()


def test_supervised_state_is_the_last_known_while_gone():
    v = _Vehicle()
    sup = VehicleSupervisor({0: v})
    sv = SupervisedVehicle(0, v, sup, [1.0] * 6)
    assert list(sv.state()) == [0.0] * 6
    sup.fail(0, "test")
    assert list(sv.state()) == [0.0] * 6     # the last state read, not the initial one
    sup.close()
