"""One client process of the multi-process test: send requests, check every answer.

Usage: ``python mp_worker.py --instance NAME --seed S --count N``; prints one JSON line and
exits 0 when every answer agreed with the reference and carried its own request id.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import traceback

import amf_selector
from helpers import assert_agrees, separated_request


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--instance", required=True)
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--count", type=int, default=50)
    args = parser.parse_args()
    ids: list[int] = []
    failures: list[str] = []
    with amf_selector.Client(args.instance, timeout=60.0) as client:
        for k in range(args.count):
            request, ref = separated_request(
                args.seed * 10_000 + k, d=[1, 8, 33][k % 3], max_targets=30
            )
            try:
                got = client.rank(**request)
                assert_agrees(got, ref, where=f"worker {args.seed} request {k}")
                ids.append(got.request_id)
            except Exception:  # report every failure, keep going
                failures.append(traceback.format_exc(limit=3))
    own = all(i >> 32 == (os.getpid() & 0xFFFF_FFFF) for i in ids)
    unique = len(set(ids)) == len(ids) and ids == sorted(ids)
    print(
        json.dumps(
            {
                "pid": os.getpid(),
                "ok": len(ids),
                "own_ids": own,
                "unique_ids": unique,
                "failures": failures,
            }
        )
    )
    return 0 if not failures and own and unique else 1


if __name__ == "__main__":
    sys.exit(main())
