"""Shared pieces of the benchmarks: machine description, result files, firmware sessions, D1 workload.

Every benchmark writes bench/results/<name>.json:
    {"benchmark": name, "machine": {...}, "results": [{"what", "value", "unit", "on", ...}], "timestamp": ...}
Benchmarks measure and never fail on time.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import random
import shutil
import signal
import statistics
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
for p in (ROOT / "host", ROOT):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from mflc.link.firmware_proc import NativeFirmware, QemuFirmware  # noqa: E402
from mflc.link.client import FirmwareClient, FirmwareRefused  # noqa: E402
from mflc.link.transport import ProcessTransport  # noqa: E402
from mflc.protocol import messages as M  # noqa: E402

RESULTS = ROOT / "bench" / "results"
NATIVE_RELEASE = ROOT / "build" / "native-release" / "mflc_fw"
STM32_ELF = ROOT / "build" / "stm32" / "mflc_fw.elf"
PLUGIN = ROOT / "build" / "tools" / "libqemu_insn.so"


# ---------------------------------------------------------------------------------------------- results


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    qemu = None
    if shutil.which("qemu-system-arm"):
        out = subprocess.run(["qemu-system-arm", "--version"], capture_output=True, text=True).stdout
        qemu = out.splitlines()[0] if out else None
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "qemu": qemu,
            "system": f"{platform.system()} {platform.release()}",
            "loadavg_1min": round(os.getloadavg()[0], 2)}  # wall-clock figures depend on what else runs


def write_result(name: str, results: list[dict], notes: list[str] | None = None) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    doc = {"benchmark": name, "machine": machine(), "results": results,
           "timestamp": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    if notes:
        doc["notes"] = notes
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def result(what: str, value, unit: str, on: str, **extra) -> dict:
    r = {"what": what, "value": value, "unit": unit, "on": on}
    r.update(extra)
    return r


def median(xs):
    return statistics.median(xs) if xs else None


def print_results(results: list[dict]) -> None:
    for r in results:
        v = r["value"]
        vs = f"{v:.3f}" if r["unit"] == "ratio" else f"{v:,.1f}" if isinstance(v, float) else f"{v:,}" if isinstance(v, int) else str(v)
        print(f"  {r['on']:>14}  {r['what']:<58} {vs:>14} {r['unit']}")


# ---------------------------------------------------------------------------------------------- sessions


def open_session(on: str, *, pin_cpu: int | None = None, icount: str | None = "shift=0,sleep=off",
                 extra_args: tuple[str, ...] = (), native_binary: Path | None = None,
                 image: Path | None = None) -> FirmwareClient:
    """A handshaken client of the native release build ("native") or the QEMU image ("qemu")."""
    if on == "native":
        binary = native_binary or (NATIVE_RELEASE if NATIVE_RELEASE.exists() else None)
        proc = NativeFirmware(binary=binary, pin_cpu=pin_cpu)
    else:
        proc = QemuFirmware(image, icount=icount, extra_args=extra_args, pin_cpu=pin_cpu)
    fw = FirmwareClient(ProcessTransport(proc), timeout=10.0)  # stalls of seconds happen on a loaded VM
    try:
        fw.hello(timeout=20.0)  # a loaded machine can take seconds to start QEMU (with a plugin)
    except BaseException:
        fw.close()
        raise
    return fw


def stop_qemu(fw: FirmwareClient) -> None:
    """Ends QEMU with SIGTERM (its plugins write their output at exit) and closes the link."""
    proc = fw.t.proc  # type: ignore[attr-defined]
    if proc.proc is not None and proc.proc.poll() is None:
        proc.proc.send_signal(signal.SIGTERM)
        try:
            proc.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            pass
    fw.close()


# ---------------------------------------------------------------------------------------------- D1 workload


def d1_disc_hash() -> int:
    """Discretisation hash of the schema's default D1 axes (firmware/core/discretise.h contract)."""
    axes = [(M.PARAMS[f"d1_{a}_min"].default, M.PARAMS[f"d1_{a}_max"].default, M.PARAMS[f"d1_{a}_step"].default)
            for a in ("x", "w", "dx")]
    blob = bytes([1, 2, 1, 0]) + b"".join(struct.pack("<iii", *a) for a in axes)
    return zlib.crc32(blob) & 0xFFFFFFFF


def d1_table() -> np.ndarray:
    return np.random.default_rng(20261214).integers(-4096, 4096, size=(165, 9), dtype=np.int16)


def cart_inputs(n: int, seed: int = 7) -> list[tuple[int, int, int, int]]:
    """Raw HIL_CART (x, xdot, theta, omega): swing section, inside the track (as tests/python/test_qemu_lockstep)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        mag = int(rng.integers(25000, 31416))
        out.append((int(rng.integers(-9800, 9801)), int(rng.integers(-2000, 2001)),
                    mag if rng.random() < 0.5 else -mag, int(rng.integers(-16000, 16001))))
    return out


# what each design ticks on and answers with
SENSOR = {"D1_SWINGUP": ("HilCartMsg", "ActCartMsg"), "D2_LEAN": ("HilCartMsg", "ActCartMsg"),
          "D2_DRONE": ("HilDroneMsg", "ActDroneMsg"), "D3_ROBOT": ("HilRobotMsg", "ActRobotMsg")}


def sensor_frames(design: str, n: int, seed: int = 7) -> list[M.Message]:
    """n deterministic sensor frames for a design (tick numbers 1..n)."""
    cls = getattr(M, SENSOR[design][0])
    frames: list[M.Message] = []
    if cls is M.HilCartMsg:
        for k, (x, xd, th, om) in enumerate(cart_inputs(n, seed)):
            frames.append(M.HilCartMsg(tick=(k + 1) & 0xFFFF, x=x, xdot=xd, theta=th, omega=om))
        return frames
    rnd = random.Random(seed)
    for k in range(n):
        if cls is M.HilDroneMsg:
            frames.append(M.HilDroneMsg(tick=(k + 1) & 0xFFFF, pos=tuple(rnd.randint(-9000, 9000) for _ in range(2)) + (1000,),
                                        vel=tuple(rnd.randint(-3000, 3000) for _ in range(3)),
                                        att=tuple(rnd.randint(-2000, 2000) for _ in range(3))))
        else:
            frames.append(M.HilRobotMsg(tick=(k + 1) & 0xFFFF, x=rnd.randint(-5000, 5000), y=rnd.randint(-5000, 5000),
                                        heading=rnd.randint(-31000, 31000), goal_dist=rnd.randint(0, 9000),
                                        goal_bearing=rnd.randint(-31000, 31000), obst_dist=rnd.randint(0, 2000),
                                        obst_bearing=rnd.randint(-31000, 31000), obst2_dist=rnd.randint(0, 3000),
                                        obst2_bearing=rnd.randint(-31000, 31000), flags=1 if k % 5 == 0 else 0))
    return frames


def design_value(design: str) -> int:
    return int(getattr(M.Design, design))


def configure(fw: FirmwareClient, design: str, *, renew: tuple[int, int] = (1, 3)) -> None:
    """Selects the design (refused -> FirmwareRefused), LOCKSTEP + GREEDY; D1: the bench table and a knowledge
    renewal at a bottom crossing at least renew[0] ticks after the last one, at the latest renew[1] ticks
    after it (d1_renew_ticks), no renewal limit."""
    if design_value(design) != M.PARAMS["design"].default:
        fw.set_param("design", design_value(design))
    if design == "D1_SWINGUP":
        fw.set_params({"d1_renew_ticks": renew[0] | renew[1] << 16, "d1_renewal_limit": 0})
        fw.push_table(0, d1_table(), version=1, disc_hash=d1_disc_hash())
    fw.set_mode(M.Mode.LOCKSTEP, M.Policy.GREEDY, seed=1)


# actions per table of each design (a Q update names a valid action; 0xFFFE/0xFFFF mark "none")
N_ACTIONS = {"D1_SWINGUP": 9, "D2_LEAN": 6, "D2_DRONE": 11, "D3_ROBOT": 15}


def q_value(state: int, action: int) -> int:
    """A deterministic Q value (Q3.12 raw) for a bench Q update."""
    return ((state * 7919 + action * 104729) % 8191) - 4095


def run_ticks(fw: FirmwareClient, frames: list[M.Message], act_cls: type, heartbeat_every: int = 20,
              stats: dict | None = None, design: str | None = None) -> int:
    """Sends the frames in lockstep (HEARTBEAT every `heartbeat_every`); returns the number of ACT frames.
    With `design`, every EXPERIENCE record of a tick is answered with a Q_UPDATE of the entry it names,
    buffered with the next sensor frame as the trainer does (host/mflc/trainer.py). stats (optional) counts
    "decisions" (actuator flags bit3), "experience" records and "q_updates"."""
    n = 0
    n_act = N_ACTIONS.get(design or "", 0)
    for k, f in enumerate(frames):
        if heartbeat_every and k % heartbeat_every == 0:
            fw.heartbeat(k)
        fw.send(f)
        a = fw.wait_for(act_cls, what="actuator frame", keep=True)
        if a.tick != f.tick:  # type: ignore[attr-defined]
            raise RuntimeError(f"lockstep: actuator frame for tick {a.tick}, expected {f.tick}")  # type: ignore[attr-defined]
        exps = [m for m in fw._queue if isinstance(m, M.ExperienceMsg)]
        fw._queue.clear()
        updates = 0
        for e in exps:
            if e.action < n_act:
                fw.q_update(e.table_id, e.state, e.action, q_value(e.state, e.action))  # goes with the next frame
                updates += 1
        if stats is not None:
            stats["decisions"] = stats.get("decisions", 0) + (1 if a.flags & 8 else 0)
            stats["experience"] = stats.get("experience", 0) + len(exps)
            stats["q_updates"] = stats.get("q_updates", 0) + updates
        n += 1
    fw.flush()
    return n


def try_design(fw: FirmwareClient, design: str, renew: tuple[int, int] = (1, 3)) -> str | None:
    """None if the firmware accepts the design, else the reason."""
    try:
        configure(fw, design, renew=renew)
    except FirmwareRefused as e:
        return f"firmware refused design {design}: {e.code}"
    return None


def now() -> float:
    return time.perf_counter()


# ---------------------------------------------------------------------------------------------- reference rate


def cartpole_rate(seconds: float = 1.0, repeats: int = 3, cpu: int | None = None) -> float:
    """The reference rate of speed figures: Gymnasium CartPole-v1's bare ``step`` (unwrapped, a fixed action,
    reset when it falls) in steps per second, the median of ``repeats`` runs of ``seconds``, on CPU ``cpu`` (the
    core the measured run used) when given. A figure divided by it compares across days and machines."""
    import gymnasium

    old = os.sched_getaffinity(0) if cpu is not None and hasattr(os, "sched_getaffinity") else None
    if old is not None:
        os.sched_setaffinity(0, {cpu})
    try:
        env = gymnasium.make("CartPole-v1").unwrapped
        env.reset(seed=0)
        rates = []
        for _ in range(repeats):
            n, t0 = 0, time.perf_counter()
            while True:
                for _ in range(1000):
                    _, _, term, _, _ = env.step(n & 1)
                    n += 1
                    if term:
                        env.reset()
                dt = time.perf_counter() - t0
                if dt >= seconds:
                    break
            rates.append(n / dt)
        return float(statistics.median(rates))
    finally:
        if old is not None:
            os.sched_setaffinity(0, old)
