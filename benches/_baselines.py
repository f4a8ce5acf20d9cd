"""What a round trip between two Python processes costs without the selector, for comparison.

* :func:`pipe_ping_pong`: one byte over a pipe and back. Each direction blocks in ``read``, so
  a round trip is two scheduler wake-ups: the machine's wake-up baseline.
* :func:`spin_ping_pong`: a counter in shared memory that both processes busy-poll. No system
  call and no wake-up: the floor of any inter-process round trip from Python on this machine.
* :func:`socket_copy`: ``size`` bytes over a Unix stream socket to a process that reads them all
  into a buffer and answers with 8 bytes: what copying the payload instead of sharing it costs.

Every function returns the seconds of each timed round trip (after warm-up).
"""

from __future__ import annotations

import mmap
import os
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np

PIPE_ECHO = r"""
import os, sys
r, w = int(sys.argv[1]), int(sys.argv[2])
while True:
    b = os.read(r, 1)
    if not b or b == b"q":
        break
    os.write(w, b)
"""

# Word 0 is the parent's counter, word 1 the child's echo; STOP ends the child. The child also
# stops if its parent dies (checked every 2**20 polls), so it never spins on forever.
STOP = (1 << 63) + 1
SPIN_ECHO = r"""
import mmap, os, sys
parent = os.getppid()
with open(sys.argv[1], "r+b") as f:
    m = mmap.mmap(f.fileno(), 64)
words = memoryview(m).cast("Q")
stop = int(sys.argv[2])
expected, polls = 1, 0
print("ready", flush=True)
while True:
    seen = words[0]
    if seen == expected:
        words[1] = expected
        expected += 1
    elif seen == stop:
        break
    else:
        polls += 1
        if polls & 0xFFFFF == 0 and os.getppid() != parent:
            break
words.release()
m.close()
"""

SOCKET_SERVER = r"""
import socket, struct, sys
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

WARMUP = 200


def pipe_ping_pong(reps: int) -> list[float]:
    """Round trips of one byte through two pipes to a second Python process."""
    to_child_r, to_child_w = os.pipe()
    from_child_r, from_child_w = os.pipe()
    child = subprocess.Popen(
        [sys.executable, "-c", PIPE_ECHO, str(to_child_r), str(from_child_w)],
        pass_fds=(to_child_r, from_child_w),
    )
    os.close(to_child_r)
    os.close(from_child_w)
    samples = []
    try:
        for i in range(WARMUP + reps):
            start = time.perf_counter()
            os.write(to_child_w, b"x")
            os.read(from_child_r, 1)
            if i >= WARMUP:
                samples.append(time.perf_counter() - start)
        os.write(to_child_w, b"q")
    finally:
        os.close(to_child_w)
        os.close(from_child_r)
        child.wait(timeout=30)
    return samples


def spin_ping_pong(reps: int) -> list[float]:
    """Round trips of a counter through shared memory, both processes busy-polling."""
    with tempfile.NamedTemporaryFile(dir="/dev/shm", prefix="amf-spin-") as f:
        f.write(bytes(64))
        f.flush()
        child = subprocess.Popen(
            [sys.executable, "-c", SPIN_ECHO, f.name, str(STOP)],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert child.stdout is not None and child.stdout.readline().startswith("ready")
        m = mmap.mmap(f.fileno(), 64)
        words = memoryview(m).cast("Q")
        samples = []
        try:
            for i in range(1, WARMUP + reps + 1):
                start = time.perf_counter()
                words[0] = i
                while words[1] != i:
                    pass
                if i > WARMUP:
                    samples.append(time.perf_counter() - start)
        finally:
            words[0] = STOP
            child.wait(timeout=30)
            words.release()
            m.close()
    return samples


def socket_copy(size: int, reps: int) -> list[float]:
    """Round trips of ``size`` bytes over a Unix stream socket to a second process."""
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
