"""Command line of the HIL simulator: run a simulated plant against the firmware (docs/HIL.md).

    python -m hil_sim cart --firmware native --seconds 10              # lockstep, as fast as possible
    python -m hil_sim cart --firmware qemu --seconds 10                # the STM32F405 image in QEMU
    python -m hil_sim cart --firmware native --seconds 5 --realtime    # 100 Hz wall clock, jitter figures
    python -m hil_sim cart --firmware /dev/ttyACM0 --seconds 30 --realtime   # a real board
    python -m hil_sim drone --firmware native --seconds 30 --goal 6 4          # D2 drone, built-in vehicle
    python -m hil_sim drone --vehicle udpin:0.0.0.0:14540 --seconds 30 --goal 6 4   # an external PX4 SITL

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
        from mflc.link.firmware_proc import QemuFirmware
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
        from mflc.link.firmware_proc import pin_self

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
            stats = bridge.run_realtime(
                args.seconds,
                policy=policy,
                epsilon=args.epsilon,
                seed=args.seed,
                callback=lambda _t, act: note(
                    float(bridge.obs[0]),
                    float(bridge.obs[2]),
                    None if act is None else act.section,  # type: ignore[attr-defined]
                ),
                plant_clock=args.plant_clock,
            )  # ACT_CART
            summary["link"] = stats.as_dict()
        else:
            fw.set_mode(M.Mode.LOCKSTEP, policy, epsilon=args.epsilon, seed=args.seed)
            ls = bridge.run_lockstep(n, lambda r: note(float(r.obs[0]), float(r.obs[2]), r.act.section))
            summary["link"] = {
                "ticks": ls.ticks,
                "wall_s": round(ls.wall_s, 3),
                "steps_per_s": round(ls.steps_per_s),
                "experiences": ls.experiences,
                "failsafe_ticks": ls.failsafe_ticks,
                "texts": ls.texts,
            }
            fw.set_mode(M.Mode.IDLE)
    summary["sim_s"] = round(bridge.ticks_run * 0.01, 2)
    summary["terminated"] = bool(bridge.terminated)
    summary["sections_ticks"] = dict(sections)
    summary["x_range_m"] = [round(track["x_min"], 3), round(track["x_max"], 3)]
    summary["closest_to_upright_rad"] = round(track["best_theta"], 4)
    summary["final_state"] = [round(float(v), 4) for v in bridge.obs]
    return summary


def cmd_drone(args: argparse.Namespace) -> dict:
    from hil_sim.bridge import DroneBridge
    from mflc.protocol import messages as M

    policy = M.Policy(POLICIES[args.policy])
    builtin = args.vehicle == "builtin"
    realtime = args.realtime or not builtin
    summary: dict = {
        "firmware": args.firmware,
        "vehicle": args.vehicle,
        "mode": "realtime" if realtime else "lockstep",
        "goal": list(args.goal),
    }
    vehicle = None
    if builtin:
        from hil_sim.mavlink_vehicle import MavlinkVehicle
        from hil_sim.plants.quadrotor import Quadrotor

        # a ground station may watch on --mavlink-out; in lockstep only the heartbeat is streamed
        vehicle = MavlinkVehicle(Quadrotor(seed=args.seed, bounds_m=10.0), args.mavlink_out, streams=realtime)
        vehicle.reset(options={"position": tuple(args.start), "altitude_m": 1.0})
    track = {"min_goal_dist_m": math.inf, "decisions": 0}
    try:
        with _open(args.firmware, realtime, args.pin) as fw:
            summary["board"] = fw.info.board
            fw.set_param("design", float(M.Design.D2_DRONE))
            fw.episode(1, 1, target=tuple(args.goal))
            bridge = DroneBridge(vehicle if builtin else args.vehicle, fw, heartbeat_every=args.heartbeat_every)

            def note(pos, act) -> None:
                d = math.hypot(pos[0] - args.goal[0], pos[1] - args.goal[1])
                track["min_goal_dist_m"] = min(track["min_goal_dist_m"], d)
                if act is not None and act.flags & 8:
                    track["decisions"] += 1

            if not realtime:
                fw.set_mode(M.Mode.LOCKSTEP, policy, epsilon=args.epsilon, seed=args.seed)
                bridge.set_mode_offboard()
                st = bridge.run_lockstep(
                    int(round(args.seconds / 0.01)), lambda r: note(r.obs.position_ned, r.act), stop_on_terminated=False
                )
                summary["link"] = {
                    "ticks": st.ticks,
                    "steps_per_s": round(st.steps_per_s),
                    "experiences": st.experiences,
                    "failsafe_ticks": st.failsafe_ticks,
                }
                fw.set_mode(M.Mode.IDLE)
            else:
                if not builtin:
                    import time

                    for _ in range(50):  # PX4 accepts offboard only while set points stream
                        bridge._read_external()
                        bridge._send(bridge.attitude_target(None))
                        time.sleep(0.01)
                bridge.set_mode_offboard()
                seen: set[int] = set()

                def rt(_tick: int, act) -> None:
                    pos = bridge._state_ned()[0]  # the built-in vehicle's pose, else the SITL's LOCAL_POSITION_NED
                    if act is not None and act.tick in seen:
                        act = None
                    elif act is not None:
                        seen.add(act.tick)
                    note(pos, act)

                rst = bridge.run_realtime(
                    args.seconds,
                    policy=policy,
                    epsilon=args.epsilon,
                    seed=args.seed,
                    callback=rt,
                    restore_mode=M.Mode.IDLE,
                    plant_clock=args.plant_clock,
                )
                summary["link"] = rst.as_dict()
            pos = bridge._state_ned()[0]
            bridge.close()
    finally:
        if vehicle is not None:
            summary["vehicle_mode"] = vehicle.pose().mode
            summary["collision"] = vehicle.pose().collision
            summary["out_of_range"] = vehicle.pose().out_of_range
            vehicle.close()
    summary["final_position_ned_m"] = [round(float(v), 3) for v in pos]
    summary["min_goal_dist_m"] = round(track["min_goal_dist_m"], 3)
    summary["decisions"] = track["decisions"]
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
    c = sub.add_parser("cart", help="the cart-pendulum against the firmware (D1)")
    c.add_argument(
        "--firmware",
        default="native",
        help="native, qemu, a serial device, a pyserial URL or can:IFACE:CHANNEL (default native)",
    )
    c.add_argument("--seconds", type=float, default=10.0, help="simulated seconds (default 10)")
    c.add_argument("--realtime", action="store_true", help="100 Hz wall clock, firmware in FREE_RUN")
    c.add_argument(
        "--plant-clock",
        choices=("firmware", "wall"),
        default="firmware",
        help="with --realtime: the plant steps one 10 ms period per control tick the firmware runs (default) "
        "or per 10 ms of wall-clock time",
    )
    c.add_argument("--policy", choices=sorted(POLICIES), default="greedy")
    c.add_argument("--epsilon", type=float, default=0.0, help="exploration probability of --policy epsilon")
    c.add_argument("--seed", type=int, default=1, help="firmware PRNG seed")
    c.add_argument(
        "--noise",
        type=float,
        nargs=4,
        metavar=("X", "XDOT", "THETA", "OMEGA"),
        help="sensor noise std per channel (m, m/s, rad, rad/s)",
    )
    c.add_argument("--noise-seed", type=int, default=0)
    c.add_argument("--x0", type=float, default=0.0, help="start cart position [m]")
    c.add_argument("--theta0", type=float, default=math.pi, help="start pole angle [rad] (pi: hanging)")
    c.add_argument("--track-limit", type=float, default=1.0, help="rail end |x| [m]; the run stops there")
    c.add_argument("--heartbeat-every", type=int, default=20, help="ticks between HEARTBEATs")
    c.add_argument("--pin", type=int, metavar="CPU", help="pin this process and a started firmware to one CPU")
    c.add_argument("--json", action="store_true", help="print the summary as JSON")
    d = sub.add_parser("drone", help="the D2 drone through MAVLink: the built-in vehicle or an external SITL")
    d.add_argument("--firmware", default="native", help="as for cart (default native)")
    d.add_argument(
        "--vehicle",
        default="builtin",
        help="builtin (lockstep unless --realtime) or a pymavlink URL of a PX4/ArduPilot SITL "
        "(udpin:0.0.0.0:14540; always real time)",
    )
    d.add_argument(
        "--mavlink-out",
        default="udpout:127.0.0.1:14550",
        help="where the built-in vehicle sends MAVLink (a ground station may listen; default QGC's port)",
    )
    d.add_argument("--seconds", type=float, default=30.0)
    d.add_argument("--realtime", action="store_true", help="100 Hz wall clock with the built-in vehicle")
    d.add_argument(
        "--plant-clock",
        choices=("firmware", "wall"),
        default="firmware",
        help="with --realtime: the plant steps one 10 ms period per control tick the firmware runs (default) "
        "or per 10 ms of wall-clock time",
    )
    d.add_argument("--goal", type=float, nargs=2, default=(6.0, 4.0), metavar=("X", "Y"), help="goal [m], NED x, y")
    d.add_argument("--start", type=float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"), help="start [m] (built-in)")
    d.add_argument("--policy", choices=sorted(POLICIES), default="greedy")
    d.add_argument("--epsilon", type=float, default=0.0)
    d.add_argument("--seed", type=int, default=1)
    d.add_argument("--heartbeat-every", type=int, default=20)
    d.add_argument("--pin", type=int, metavar="CPU")
    d.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "drone":
            if args.pin is not None:
                from mflc.link.firmware_proc import pin_self

                pin_self(args.pin)
            summary = cmd_drone(args)
        else:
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
