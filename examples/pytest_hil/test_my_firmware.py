"""An example of a HIL test written against the mflc pytest plugin only (no conftest, no project test helpers).

Run it on the QEMU image and on the native build (the plugin is installed with the package)::

    pytest examples/pytest_hil --mflc-firmware native,qemu

The firmware boots, receives a table through a verified transfer, and answers a sensor frame: with every
state of the D1 knowledge preferring the largest substitute target (+0.2 m, eq. 2.1 x_T = x + dx) the swing
PD pushes the cart towards +x; preferring the smallest (-0.2 m), towards -x.
"""

from __future__ import annotations

import math

import numpy as np

from mflc.protocol import messages as M


def _answer(rig, design, action: int, version: int) -> M.ActCartMsg:
    spec = design.tables[0]
    table = np.zeros((spec.n_states, spec.n_actions), dtype=np.int16)
    table[:, action] = 4096  # 1.0 in Q3.12 for one action in every state, 0 elsewhere
    st = rig.fw.push_table(spec.table_id, table, version=version, disc_hash=spec.disc_hash,
                           frac_bits=spec.frac_bits)
    assert st.state == M.TableState.READY  # verified, swapped in at the next tick boundary
    rig.fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY)
    rig.fw.episode(1, version)  # EPISODE start
    rig.bridge.reset()  # the seed's start: hanging at rest at x = 0
    act = rig.bridge.step().act  # one sensor frame (x = 0, theta = pi) -> the firmware's actuator frame
    assert rig.fw.table_crc(spec.table_id) == rig.fw.image_crc(table)  # it ran on exactly this table
    rig.fw.episode(2, version)  # EPISODE end
    rig.bridge.step()
    return act


def test_table_decides_the_actuator_answer(mflc_rig) -> None:
    design = mflc_rig.configure("d1_subject1_random")
    n = design.tables[0].n_actions
    right = _answer(mflc_rig, design, n - 1, version=10)
    left = _answer(mflc_rig, design, 0, version=11)
    assert right.section == M.Section.SWING and left.section == M.Section.SWING
    assert right.volts_si > 0.5 and left.volts_si < -0.5  # towards x_T = +0.2 m, then x_T = -0.2 m
    assert math.isclose(right.volts_si, -left.volts_si, rel_tol=0.05)  # the same PD, mirrored
