"""Command line of the HIL simulator: run a simulated plant against the firmware (docs/HIL.md).

    python -m hil_sim cart --firmware native --seconds 10              # lockstep, as fast as possible
    python -m hil_sim cart --firmware qemu --seconds 10                # the STM32F405 image in QEMU
    python -m hil_sim cart --firmware native --seconds 5 --realtime    # 100 Hz wall clock, jitter figures
    python -m hil_sim cart --firmware /dev/ttyACM0 --seconds 30 --realtime   # a real board

The firmware runs with the tables it holds (push them first with the host CLI); the summary says what the
controller did (sections, swing-up, cart travel) and how fast the link went. ``--json`` prints it as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from collections.abc import Sequence

from mflc.errors import MflcError

SECTIONS = {0: "idle", 1: "swing", 2: "inverted", 3: "init", 4: "lean", 5: "safe"}
POLICIES = {"greedy": 0, "epsilon": 1, "roulette": 2}


def _open(firmware: str, realtime: bool, pin: int | None):
    from mflc.link.client import FirmwareClient, open_firmware

    if firmware == "qemu" and realtime:
        # real time needs the guest clock to follow the host clock: QEMU without -icount
        from hil_sim.firmware_proc import QemuFirmware
        from mflc.link.transport import ProcessTransport

        fw = FirmwareClient(ProcessTransport(QemuFirmware(icount=None, pin_cpu=pin)))
        try:
            fw.hello()
        except BaseException:
            fw.close()
            raise
        return fw
    return open_firmware(firmware, pin_cpu=pin)


def cmd_cart(args: argparse.Namespace) -> dict:
    from hil_sim.bridge import CartBridge
    from hil_sim.plants.cart_pendulum import CartPendulum, CartPendulumParams
    from hil_sim.sensors import SensorModel
    from mflc.protocol import messages as M

    plant = CartPendulum(CartPendulumParams(track_limit_m=args.track_limit))
    plant.reset(options={"state": [args.x0, 0.0, args.theta0, 0.0]})
    sensors = None
    if args.noise:
        sensors = SensorModel(4, noise_std=args.noise, seed=args.noise_seed)
    policy = M.Policy(POLICIES[args.policy])
    summary: dict = {"firmware": args.firmware, "mode": "realtime" if args.realtime else "lockstep"}
    if args.pin is not None:
        from hil_sim.firmware_proc import pin_self

        pin_self(args.pin)  # simulator and firmware on one core: several times faster on small VMs
    with _open(args.firmware, args.realtime, args.pin) as fw:
        summary["board"], summary["design"] = fw.info.board, fw.info.design
        bridge = CartBridge(plant, fw, sensors, heartbeat_every=args.heartbeat_every)
        n = int(round(args.seconds / 0.01))
        sections: Counter[str] = Counter()
        track = {"x_min": math.inf, "x_max": -math.inf, "best_theta": math.inf}

        def note(x: float, theta: float, section: int | None) -> None:
            track["x_min"] = min(track["x_min"], x)
            track["x_max"] = max(track["x_max"], x)
            track["best_theta"] = min(track["best_theta"], abs(theta))
            if section is not None:
                sections[SECTIONS.get(section, str(section))] += 1

        if args.realtime:
            stats = bridge.run_realtime(args.seconds, policy=policy, epsilon=args.epsilon, seed=args.seed,
                                        callback=lambda _t, act: note(float(bridge.obs[0]), float(bridge.obs[2]),
                                                                      None if act is None else act.section))
            summary["link"] = stats.as_dict()
        else:
            fw.set_mode(M.Mode.LOCKSTEP, policy, epsilon=args.epsilon, seed=args.seed)
            stats = bridge.run_lockstep(n, lambda r: note(float(r.obs[0]), float(r.obs[2]), r.act.section))
            summary["link"] = {"ticks": stats.ticks, "wall_s": round(stats.wall_s, 3),
                               "steps_per_s": round(stats.steps_per_s), "experiences": stats.experiences,
                               "failsafe_ticks": stats.failsafe_ticks, "texts": stats.texts}
            fw.set_mode(M.Mode.IDLE)
    summary["sim_s"] = round(bridge.ticks_run * 0.01, 2)
    summary["terminated"] = bool(bridge.terminated)
    summary["sections_ticks"] = dict(sections)
    summary["x_range_m"] = [round(track["x_min"], 3), round(track["x_max"], 3)]
    summary["closest_to_upright_rad"] = round(track["best_theta"], 4)
    summary["final_state"] = [round(float(v), 4) for v in bridge.obs]
    return summary


def _print(summary: dict) -> None:
    link = summary.pop("link")
    for k, v in summary.items():
        print(f"{k:24s} {v}")
    print("link:")
    for k, v in link.items():
        print(f"  {k:22s} {round(v, 3) if isinstance(v, float) else v}")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil_sim", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("cart", help="the cart-pendulum against the firmware (D1/D2 lean)")
    c.add_argument("--firmware", default="native",
                   help="native, qemu, a serial device, a pyserial URL or can:IFACE:CHANNEL (default native)")
    c.add_argument("--seconds", type=float, default=10.0, help="simulated seconds (default 10)")
    c.add_argument("--realtime", action="store_true", help="100 Hz wall clock, firmware in FREE_RUN")
    c.add_argument("--policy", choices=sorted(POLICIES), default="greedy")
    c.add_argument("--epsilon", type=float, default=0.0, help="exploration probability of --policy epsilon")
    c.add_argument("--seed", type=int, default=1, help="firmware PRNG seed")
    c.add_argument("--noise", type=float, nargs=4, metavar=("X", "XDOT", "THETA", "OMEGA"),
                   help="sensor noise std per channel (m, m/s, rad, rad/s)")
    c.add_argument("--noise-seed", type=int, default=0)
    c.add_argument("--x0", type=float, default=0.0, help="start cart position [m]")
    c.add_argument("--theta0", type=float, default=math.pi, help="start pole angle [rad] (pi: hanging)")
    c.add_argument("--track-limit", type=float, default=1.0, help="rail end |x| [m]; the run stops there")
    c.add_argument("--heartbeat-every", type=int, default=20, help="ticks between HEARTBEATs")
    c.add_argument("--pin", type=int, metavar="CPU", help="pin this process and a started firmware to one CPU")
    c.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = ap.parse_args(argv)
    try:
        summary = cmd_cart(args)
    except MflcError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        _print(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
