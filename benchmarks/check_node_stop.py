"""Does the node stop on SIGTERM, every time? Starts and stops it ``--cycles`` times and counts.

    python benchmarks/check_node_stop.py [--cycles 25] [--state inactive] [--rate 10] [--size 384x400]

Each cycle starts ``depth_lifecycle_node`` as its own process (localhost-only discovery on a private
domain; the packaged weights when present, else ``checkpoint: none``), brings it to ``--state``
(``unconfigured``; ``inactive``: configured; ``active``: configured and activated) while this
process publishes four synchronised fisheye streams at ``--rate`` Hz, waits ``--wait`` seconds,
sends SIGTERM (what systemd, ``docker stop`` or a launch file's shutdown send) and times the exit. A
node still running ``--timeout`` seconds later is a miss: it gets SIGABRT, which makes Python print
every Python thread's stack (it runs with ``-X faulthandler``; no core file) into ``--logs``, and
the count goes on. An exit status other than 0 is a failure too. Each cycle's node has a name of
its own, so a node of an earlier cycle still known to discovery answers no request.

An inactive managed node is the case that used to hang: it has no subscription and no timer, so
nothing but the signal can wake its executor (before ``spin_until_shutdown``, 2 misses in 20).
Linux only.
"""

from __future__ import annotations

import argparse
import os
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", "74")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a source checkout
sys.path.insert(0, str(ROOT / "benchmarks"))

from lifecycle_msgs.msg import Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState  # noqa: E402

from bench_node_idle import WEIGHTS, node_env, start_cameras, stop_cameras  # noqa: E402

STATES = ("unconfigured", "inactive", "active")


def _transition(client, transition_id: int, timeout_s: float) -> bool:
    future = client.call_async(ChangeState.Request(transition=Transition(id=transition_id)))
    deadline = time.monotonic() + timeout_s
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.05)
    return future.done() and future.exception() is None and future.result().success


def _cycle(k: int, node, args, cache: str, logs: Path) -> tuple[float | None, int]:
    """One start, bring-up and SIGTERM: (seconds to exit, or None for a miss; the exit status)."""
    checkpoint = "default" if WEIGHTS.is_file() else "none"
    name = f"depth_node_c{k}"
    cmd = [sys.executable, "-X", "faulthandler", "-m", "freeomnimvs_ros.ros.depth_lifecycle_node", "--ros-args",
           "-r", f"__node:={name}", "-p", f"checkpoint:={checkpoint}", "-p", f"torch_threads:={args.threads}",
           "-p", "use_camera_info:=false", "-p", f"sweep_cache_dir:={cache}"]
    log = logs / f"cycle_{k}.log"
    client = node.create_client(ChangeState, f"/{name}/change_state")
    proc = None
    try:
        with log.open("w") as out:
            proc = subprocess.Popen(cmd, cwd=ROOT, env=node_env(), stdout=out, stderr=subprocess.STDOUT)
            deadline = time.monotonic() + 60
            while not client.wait_for_service(timeout_sec=0.5):
                if proc.poll() is not None:
                    raise RuntimeError(f"cycle {k}: the node exited with status {proc.returncode} before it came up "
                                       f"(see {log})")
                if time.monotonic() > deadline:
                    raise RuntimeError(f"cycle {k}: the node did not come up within 60 s (see {log})")
            steps = {"unconfigured": [], "inactive": [Transition.TRANSITION_CONFIGURE],
                     "active": [Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE]}[args.state]
            for step in steps:
                if not _transition(client, step, 120):
                    raise RuntimeError(f"cycle {k}: transition {step} failed (see {log})")
            time.sleep(args.wait)
            stop_at = time.monotonic()
            proc.terminate()
            try:
                return_code = proc.wait(timeout=args.timeout)
                return time.monotonic() - stop_at, return_code
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGABRT)  # faulthandler: every Python thread's stack into the log
                try:
                    return None, proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    return None, proc.wait(timeout=30)
    finally:
        node.destroy_client(client)
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=25, help="starts and stops")
    parser.add_argument("--state", choices=STATES, default="inactive", help="the state SIGTERM finds the node in")
    parser.add_argument("--wait", type=float, default=3.0, help="seconds in that state before SIGTERM")
    parser.add_argument("--timeout", type=float, default=15.0, help="seconds after SIGTERM that count as a miss")
    parser.add_argument("--rate", type=float, default=10.0, help="camera frame rate, Hz")
    parser.add_argument("--size", default="384x400", help="fisheye image size HxW")
    parser.add_argument("--threads", type=int, default=2, help="the node's torch_threads")
    parser.add_argument("--logs", type=Path, default=None, help="folder for each cycle's node output (default: a temp one)")
    args = parser.parse_args()
    if args.cycles < 1 or args.timeout <= 0 or args.wait < 0:
        parser.error("--cycles must be at least 1, --timeout over 0 and --wait 0 or more")
    h, w = (int(v) for v in args.size.lower().split("x"))
    logs = args.logs or Path(tempfile.mkdtemp(prefix="node_stop_"))
    logs.mkdir(parents=True, exist_ok=True)
    print(f"each cycle's node output: {logs}", flush=True)
    # SIGABRT on a miss: the stacks, not a core file. Set here, before any thread, for the nodes to
    # inherit (a preexec_fn is not safe in a process with threads)
    resource.setrlimit(resource.RLIMIT_CORE, (0, resource.getrlimit(resource.RLIMIT_CORE)[1]))
    node, cameras, executor = start_cameras("check_node_stop", args.size, args.rate)
    stops: list[float] = []
    misses: list[int] = []
    failed: list[tuple[int, int]] = []  # (cycle, exit status) of the stops that were not clean
    error = None
    try:
        with tempfile.TemporaryDirectory() as cache:
            for k in range(args.cycles):
                stop_s, return_code = _cycle(k, node, args, cache, logs)
                if stop_s is None:
                    misses.append(k)
                    print(f"cycle {k}: MISSED SIGTERM (still running after {args.timeout:g} s; stacks in "
                          f"{logs / f'cycle_{k}.log'})", flush=True)
                    continue
                stops.append(stop_s)
                if return_code != 0:
                    failed.append((k, return_code))
                print(f"cycle {k}: exited {stop_s:.2f} s after SIGTERM, exit status {return_code}", flush=True)
    except RuntimeError as exc:  # a node that did not come up: the cycles so far still count
        error = exc
        print(f"stopped early: {exc}", flush=True)
    finally:
        stop_cameras(node, cameras, executor)
    cycles = len(stops) + len(misses)
    print(f"\ndepth_lifecycle_node {args.state}, 4 cameras {w}x{h} at {args.rate:g} Hz, SIGTERM after {args.wait:g} s")
    print(f"missed: {len(misses)} of {cycles}" + (f" (cycles {misses})" if misses else ""))
    print(f"exit status other than 0: {len(failed)} of {cycles}" + (f" (cycle, status: {failed})" if failed else ""))
    if stops:
        print(f"exit after SIGTERM: median {statistics.median(stops):.2f} s, min {min(stops):.2f}, max {max(stops):.2f}")
    return 2 if error else (1 if misses or failed else 0)


if __name__ == "__main__":
    sys.exit(main())
