"""The main job's start-up: ``acrossvam demo`` from launch until its panel answers on 127.0.0.1.

Runs the demo as a new process (as a user would, `.venv` present), into a temporary session folder,
and polls the panel's address until it serves the page; then stops the demo. Where
``data/simvrs-demo-v2`` does not exist yet the demo renders its clips first, as on a fresh clone
(``--fresh-data`` always renders them, into a temporary folder); the JSON says which. Writes
``benchmarks/results/demo.json``; the target is at most 3 minutes on 2 cores.

    .venv/bin/python benchmarks/bench_demo.py [--fresh-data]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

OUT = Path(__file__).parent / "results" / "demo.json"
ROOT = Path(__file__).parent.parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fresh-data", action="store_true", help="render the demo's clips from scratch")
    ap.add_argument("--timeout", type=float, default=600.0)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    port = _free_port()
    exe = Path(sys.executable).parent / "acrossvam"
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "simvrs-demo-v2" if args.fresh_data else ROOT / "data" / "simvrs-demo-v2"
        rendered = not (data / "dataset.json").is_file()
        cmd = [
            str(exe),
            "demo",
            "--data",
            str(data),
            "--out",
            str(Path(tmp) / "session"),
            "--port",
            str(port),
        ]
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        ready = None
        try:
            while time.perf_counter() - t0 < args.timeout and proc.poll() is None:
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=1) as r:
                        if r.status == 200:
                            ready = time.perf_counter() - t0
                            break
                except OSError:
                    time.sleep(0.25)
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                out, _ = proc.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, _ = proc.communicate()
        if args.fresh_data:
            shutil.rmtree(data, ignore_errors=True)
    session_line = next((ln for ln in out.splitlines() if "session ready in" in ln), None)
    result = {
        "machine": f"{os.uname().machine}, {os.cpu_count()} cores",
        "command": "acrossvam demo (panel on 127.0.0.1)",
        "fresh_data": args.fresh_data,
        "rendered_clips_first": rendered,
        "seconds_to_panel": round(ready, 1) if ready is not None else None,
        "session_line": session_line,
        "target_seconds": 180,
        "meets_target": ready is not None and ready <= 180,
        "loadavg": os.getloadavg(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    if ready is None:
        print(out[-3000:], file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
