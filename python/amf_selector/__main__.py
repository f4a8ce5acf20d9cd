"""``python -m amf_selector --version``: the package's, the selector binary's and the wire versions.

Useful to check an environment in one line: a client and a selector speak to each other only
when their wire protocol versions agree.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from collections.abc import Sequence

from . import PROTOCOL_VERSION, __version__
from .process import default_selector_binary


def version_lines() -> list[str]:
    """Return the client's version line and the selector binary's (or why there is none)."""
    lines = [f"amf-selector {__version__} (Python client, wire protocol {PROTOCOL_VERSION})"]
    binary = default_selector_binary()
    try:
        proc = subprocess.run(
            [str(binary), "--version"], capture_output=True, text=True, timeout=30, check=True
        )
        lines.append(f"{proc.stdout.strip()}: {binary}")
    except (OSError, subprocess.SubprocessError) as err:
        lines.append(f"no selector binary at {binary} ({err})")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m amf_selector",
        description="The amf_selector package. Run the selector with `amf-selector serve`.",
    )
    parser.add_argument(
        "--version", action="store_true", help="print the versions of the client and the selector"
    )
    args = parser.parse_args(argv)
    if not args.version:
        parser.print_help()
        return 0
    print("\n".join(version_lines()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
