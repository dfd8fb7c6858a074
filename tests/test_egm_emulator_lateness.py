"""The virtual EGM controller does not charge its own lateness to the PC.

``\\CommTimeout`` is the time the PC leaves the controller without a command. When the
emulator's thread is not run for a while (a busy host), it sends nothing meanwhile, so the
PC has nothing to answer: that time must not end the guidance. A PC that stays silent while
the controller sends on time still ends it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ftbridge.drivers.egm_codec import MciState
from ftbridge.sim_devices.egm_emulator import EgmController, EgmEmulatorConfig

COMM_TIMEOUT_S = 0.2


class StillRobot:
    def robot_measurement(self, t_s: float) -> tuple[NDArray[np.float64], None]:
        return np.eye(4), None

    def command_pose(self, A_B_F_target: NDArray[np.float64], t_s: float) -> None:
        pass


def guiding_controller() -> EgmController:
    config = EgmEmulatorConfig(
        pc_host="127.0.0.1", pc_port=6510, mode="guidance", comm_timeout_s=COMM_TIMEOUT_S
    )
    controller = EgmController(config, StillRobot(), 0.0)
    controller.start_session(0.0)
    return controller


def test_a_controller_late_by_far_more_than_the_timeout_keeps_guiding() -> None:
    controller = guiding_controller()
    assert controller.due(0.01)
    # the emulator's thread was not run for 1 s: it sends its backlog now
    assert controller.due(1.0)
    assert controller.mci_state is MciState.RUNNING
    assert controller.comm_timeouts == 0


def test_a_silent_pc_still_ends_the_guidance_of_a_controller_on_time() -> None:
    controller = guiding_controller()
    t = 0.0
    while t < 2 * COMM_TIMEOUT_S:
        t += 0.004
        controller.due(t)
    assert controller.mci_state is MciState.ERROR
    assert controller.comm_timeouts == 1
