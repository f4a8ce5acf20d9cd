"""Transport latency: Python client -> selector -> Python, against a Unix-socket copy.

For each payload size the script measures, in the same run and on the same machine:

* ``shm``: a ``ping`` request through the real ``amf-selector serve`` process over iceoryx2 shared
  memory. The payload is loaned and (as a zero-copy producer would) written in place once before
  timing; each timed round trip is loan, header, send, notify, the selector's validation of the
  envelope and section table, its answer and the client's wake-up.
* ``shm+fill``: the same, plus one ``np.copyto`` of the payload into the loan, which is what a
  producer pays that holds its data elsewhere.
* ``socket``: the same bytes sent over a Unix stream socket to a second process that reads them all
  into a preallocated buffer and answers with 8 bytes.

Results go to ``benches/results/transport_latency.json`` and a Markdown table to stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import amf_selector

KIB = 1 << 10
MIB = 1 << 20
DEFAULT_SIZES = [KIB, 16 * KIB, 256 * KIB, 4 * MIB, 64 * MIB, 256 * MIB]

SOCKET_SERVER = r"""
import socket, struct, sys
import numpy as np
path = sys.argv[1]
srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
srv.bind(path); srv.listen(1)
print("ready", flush=True)
conn, _ = srv.accept()
buf = None
while True:
    head = conn.recv(8, socket.MSG_WAITALL)
    if len(head) < 8:
        break
    (n,) = struct.unpack("<Q", head)
    if buf is None or len(buf) < n:
        buf = bytearray(n)
    view = memoryview(buf)[:n]
    got = 0
    while got < n:
        got += conn.recv_into(view[got:], n - got)
    conn.sendall(head)
"""


def repetitions(size: int, budget_s: float) -> int:
    """Fewer repetitions for large payloads, at least 10, so each size takes about ``budget_s``."""
    guess = budget_s / max(size / (2 * 1024**3), 20e-6)
    return int(min(2000, max(10, guess)))


def percentile(samples: list[float], q: float) -> float:
    """Return the ``q``-th percentile (0-100) of ``samples``."""
    return float(np.percentile(np.asarray(samples), q))


def bench_shm(client: amf_selector.Client, size: int, reps: int, fill: bool) -> list[float]:
    """Round-trip seconds of ``reps`` pings of ``size`` bytes."""
    source = np.random.default_rng(0).integers(0, 255, size, dtype=np.uint8) if fill else None
    for _ in range(5):  # warm-up: the first loans map the segment
        client.ping(size, fill_from=source)
    return [client.ping(size, fill_from=source) for _ in range(reps)]


def bench_socket(size: int, reps: int) -> list[float]:
    """Round-trip seconds of ``reps`` Unix-socket sends of ``size`` bytes to another process."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "echo.sock")
        server = subprocess.Popen(
            [sys.executable, "-c", SOCKET_SERVER, path], stdout=subprocess.PIPE, text=True
        )
        try:
            assert server.stdout is not None and server.stdout.readline().startswith("ready")
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.connect(path)
            payload = np.random.default_rng(0).integers(0, 255, size, dtype=np.uint8).tobytes()
            head = size.to_bytes(8, "little")
            samples = []
            for i in range(reps + 1):
                start = time.perf_counter()
                sock.sendall(head)
                sock.sendall(payload)
                sock.recv(8, socket.MSG_WAITALL)
                if i > 0:  # the first round trip warms the buffers
                    samples.append(time.perf_counter() - start)
            sock.close()
        finally:
            server.wait(timeout=30)
    return samples


def start_selector(binary: str, instance: str) -> subprocess.Popen[str]:
    """Start ``amf-selector serve`` and wait for its ready line."""
    proc = subprocess.Popen(
        [binary, "serve", "--instance", instance],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.startswith("ready"):
        proc.kill()
        raise RuntimeError(f"selector did not start: {line!r}")
    return proc


def main() -> None:
    """Run the benchmark and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--binary", default=str(Path(__file__).parents[1] / "target/release/amf-selector")
    )
    parser.add_argument("--sizes", type=int, nargs="*", default=DEFAULT_SIZES, help="payload bytes")
    parser.add_argument("--budget", type=float, default=1.5, help="seconds per size and method")
    parser.add_argument(
        "--output", default=str(Path(__file__).parent / "results/transport_latency.json")
    )
    args = parser.parse_args()

    instance = f"bench-transport-{os.getpid()}"
    selector = start_selector(args.binary, instance)
    rows = []
    try:
        with amf_selector.Client(
            instance=instance, max_request_bytes=max(args.sizes) + MIB
        ) as client:
            for size in args.sizes:
                reps = repetitions(size, args.budget)
                row: dict[str, object] = {"bytes": size, "repetitions": reps}
                for name, samples in [
                    ("shm", bench_shm(client, size, reps, fill=False)),
                    ("shm_fill", bench_shm(client, size, reps, fill=True)),
                    ("socket", bench_socket(size, reps)),
                ]:
                    row[name] = {
                        "median_us": statistics.median(samples) * 1e6,
                        "p99_us": percentile(samples, 99) * 1e6,
                    }
                rows.append(row)
                print(f"{size:>11} B  done", file=sys.stderr, flush=True)
    finally:
        selector.terminate()
        selector.wait(timeout=30)

    result = {
        "benchmark": "transport_latency",
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()},
        "python": platform.python_version(),
        "rows": rows,
    }
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(result, indent=2) + "\n")

    print(
        "| payload | shm median (µs) | shm p99 | shm + fill median "
        "| socket median (µs) | socket p99 | socket / shm |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        shm, fill, sock = r["shm"], r["shm_fill"], r["socket"]  # type: ignore[index]
        print(
            f"| {human(r['bytes'])} | {shm['median_us']:.1f} | {shm['p99_us']:.1f} | "  # type: ignore[index]
            f"{fill['median_us']:.1f} | {sock['median_us']:.1f} | {sock['p99_us']:.1f} | "
            f"{sock['median_us'] / shm['median_us']:.1f}× |"
        )


def human(n: object) -> str:
    """1024 -> '1 KiB'."""
    size = int(n)  # type: ignore[call-overload]
    for unit, scale in (("MiB", MIB), ("KiB", KIB)):
        if size >= scale:
            return f"{size // scale} {unit}"
    return f"{size} B"


if __name__ == "__main__":
    main()
