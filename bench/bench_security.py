"""What mutual TLS and the access policy cost (issue 24's closing figures; no asserts), each beside
the plain-TCP figure measured in the same run, the runs alternated:

* lockstep real-time factor of the paper scenario over ``fjr router`` (drive and controller hosts
  as Zenoh clients), plain TCP and mTLS (+ the access policy on the router); and peer to peer
  (``fjr run``'s default), plain TCP and mTLS + access control on both peers;
* realtime for ``--realtime-seconds`` at 1 kHz, peer to peer, plain TCP and mTLS + access control:
  deadline misses, release lateness, command latency p99, commands lost and late.

Every run is a real ``run_scenario`` in a child interpreter (bench/bench_bridge.py's harness); the
router is a real ``fjr router`` process; the certificates come from ``fjr certs init`` in a
temporary folder.

Run: ``.venv/bin/python bench/bench_security.py [--duration 5] [--repeat 3] [--realtime-seconds 60]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_bridge

from bridge.security import certs
from bridge.transport import free_tcp_port


def _router(endpoint: str, lab: Path | None, folder: Path) -> subprocess.Popen[str]:
    scenario = folder / f"router-{endpoint.split(':')[-1]}.toml"
    tls = f'\n[transport.zenoh.tls]\ndir = "{lab}"\n' if lab else ""
    scenario.write_text(f'[transport.zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\n{tls}')
    process = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "router", str(scenario)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=bench_bridge.ROOT,
    )  # fmt: skip
    line = process.stdout.readline() if process.stdout else ""
    if '"ready": true' not in line:
        process.kill()
        error = process.stderr.read() if process.stderr else ""
        raise RuntimeError(f"fjr router did not start: {line}{error}")
    return process


def _overrides(lab: Path | None, endpoint: str | None) -> dict[str, Any]:
    overrides: dict[str, Any] = {}
    if lab is not None:
        overrides["transport.zenoh.tls.dir"] = str(lab)
    if endpoint is not None:
        overrides.update({"transport.zenoh.mode": "client", "transport.zenoh.connect": [endpoint]})
    return overrides


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--duration", type=float, default=5.0, help="simulated seconds per lockstep run")
    parser.add_argument("--repeat", type=int, default=3, help="lockstep runs per setting (alternated)")
    parser.add_argument("--realtime-seconds", type=float, default=60.0, help="each realtime run (0: skip)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="fjr-bench-certs-") as tmp:
        folder = Path(tmp)
        lab = folder / "lab"
        certs.init(lab)
        print(
            f"lockstep real-time factor, paper scenario, {args.duration:g} s simulated, best of {args.repeat}"
        )
        settings = {
            "router, plain TCP": (None, "tcp"),
            "router, mTLS + ACL": (lab, "tls"),
            "peer to peer, plain TCP": (None, None),
            "peer to peer, mTLS + ACL": (lab, None),
        }
        results: dict[str, list[float]] = {label: [] for label in settings}
        for _ in range(args.repeat):
            for label, (chosen_lab, scheme) in settings.items():
                router = endpoint = None
                if scheme is not None:
                    endpoint = f"{scheme}/127.0.0.1:{free_tcp_port()}"
                    router = _router(endpoint, chosen_lab, folder)
                try:
                    bench_bridge.COMMON_OVERRIDES.clear()
                    bench_bridge.COMMON_OVERRIDES.update(_overrides(chosen_lab, endpoint))
                    result = bench_bridge.lockstep("zenoh", args.duration, None, False)
                finally:
                    if router is not None:
                        router.terminate()
                        router.communicate(timeout=30)
                if result.get("failure"):
                    print(f"  {label}: RUN FAILED ({result['failure']})", flush=True)
                results[label].append(result["real_time_factor"])
        for label, values in results.items():
            rounded = json.dumps([round(v, 2) for v in values])
            print(f"  {label:<28} RTF best {max(values):5.2f}  all {rounded}")
        if args.realtime_seconds > 0:
            print(f"realtime at 1 kHz, peer to peer, {args.realtime_seconds:g} s each")
            for label, chosen_lab in (("plain TCP", None), ("mTLS + ACL", lab)):
                bench_bridge.COMMON_OVERRIDES.clear()
                bench_bridge.COMMON_OVERRIDES.update(_overrides(chosen_lab, None))
                result = bench_bridge.realtime("zenoh", args.realtime_seconds, None, False)
                bench_bridge.print_realtime(label, result)


if __name__ == "__main__":
    main()
