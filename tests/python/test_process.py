"""``amf_selector.selector_process``: a selector owned by a script, started and stopped."""

from __future__ import annotations

from pathlib import Path

import pytest

import amf_selector
from helpers import assert_agrees, separated_request


def test_a_script_owned_selector_serves_and_stops(selector_bin: Path):
    request, ref = separated_request(31)
    with amf_selector.selector_process(selector_bin, config="[engine]\nthreads = 1\n") as name:
        with amf_selector.Client(name, timeout=60.0) as client:
            assert_agrees(client.rank(**request), ref)
    # Stopped with SIGTERM on leaving the block: the instance is gone.
    with pytest.raises(amf_selector.SelectorNotRunning):
        amf_selector.Client(name, connect_timeout=0.0)


def test_a_bad_configuration_is_reported_with_the_selector_log(selector_bin: Path):
    with pytest.raises(RuntimeError, match="engine.threads"):
        with amf_selector.selector_process(selector_bin, config="[engine]\nthreads = 0\n"):
            pass


def test_a_missing_binary_names_the_build_command(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="cargo build --release"):
        with amf_selector.selector_process(tmp_path / "amf-selector"):
            pass


def test_the_default_binary_honours_the_environment(monkeypatch, tmp_path: Path):
    monkeypatch.setenv("AMF_SELECTOR_BIN", str(tmp_path / "x"))
    assert amf_selector.default_selector_binary() == tmp_path / "x"
