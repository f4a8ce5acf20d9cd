"""The ctypes mirror against ``amf-selector wire-layout --json``: the two languages cannot drift."""

from __future__ import annotations

import ctypes
import json
import subprocess

import pytest

from amf_selector import wire

_ELEMENT_NAMES = {
    ctypes.c_uint8: "u8",
    ctypes.c_uint32: "u32",
    ctypes.c_uint64: "u64",
    ctypes.c_double: "f64",
    wire.SectionEntry: "SectionEntry",
}
_STRUCTS = {
    "SectionEntry": wire.SectionEntry,
    "RequestHeader": wire.RequestHeader,
    "ResponseHeader": wire.ResponseHeader,
}


@pytest.fixture(scope="module")
def layout(selector_bin):
    out = subprocess.run(
        [str(selector_bin), "wire-layout", "--json"],
        check=True,
        capture_output=True,
        text=True,
        timeout=30,
    )
    return json.loads(out.stdout)


def python_fields(struct: type[ctypes.Structure]) -> list[dict]:
    fields = []
    for name, ctype in struct._fields_:
        count = 1
        if issubclass(ctype, ctypes.Array):
            count, ctype = ctype._length_, ctype._type_
        fields.append(
            {
                "name": name,
                "offset": getattr(struct, name).offset,
                "type": _ELEMENT_NAMES[ctype],
                "count": count,
            }
        )
    return fields


@pytest.mark.parametrize("name", sorted(_STRUCTS))
def test_struct_matches_rust(layout, name):
    rust = layout["structs"][name]
    struct = _STRUCTS[name]
    assert struct.type_name() == rust["type_name"]
    assert ctypes.sizeof(struct) == rust["size"]
    assert ctypes.alignment(struct) == rust["align"]
    got = python_fields(struct)
    for i, (mine, theirs) in enumerate(zip(got, rust["fields"], strict=False)):
        assert mine == theirs, f"{name} field {i}: python {mine} != rust {theirs}"
    assert len(got) == len(rust["fields"]), f"{name}: {len(got)} fields vs {len(rust['fields'])}"


def test_no_unmirrored_struct(layout):
    assert set(layout["structs"]) == set(_STRUCTS)


@pytest.mark.parametrize(
    ("key", "enum"),
    [
        ("dtypes", wire.DType),
        ("fields", wire.Field),
        ("error_codes", wire.ErrorCode),
        ("objectives", wire.Objective),
        ("kinds", wire.Kind),
        ("modes", wire.Mode),
        ("compute_devices", wire.ComputeDevice),
        ("cross_precisions", wire.CrossPrecision),
        ("device_fallbacks", wire.DeviceFallback),
        ("kernels", wire.Kernel),
        ("precisions", wire.Precision),
    ],
)
def test_code_table_matches_rust(layout, key, enum):
    assert enum.table() == layout[key]


def test_constants_match_rust(layout):
    assert layout["protocol_version"] == wire.PROTOCOL_VERSION
    assert layout["request_magic"] == wire.REQUEST_MAGIC
    assert layout["response_magic"] == wire.RESPONSE_MAGIC
    assert layout["max_sections"] == wire.MAX_SECTIONS
    assert layout["max_ndim"] == wire.MAX_NDIM
    assert layout["section_align"] == wire.SECTION_ALIGN
    assert layout["message_capacity"] == wire.MESSAGE_CAPACITY
    assert layout["payload_element"] == wire.PAYLOAD_ELEMENT
    known = {
        "protocol_version",
        "request_magic",
        "response_magic",
        "max_sections",
        "max_ndim",
        "section_align",
        "message_capacity",
        "payload_element",
        "structs",
        "dtypes",
        "fields",
        "error_codes",
        "objectives",
        "kinds",
        "modes",
        "compute_devices",
        "cross_precisions",
        "device_fallbacks",
        "kernels",
        "precisions",
        "services",
    }
    assert set(layout) == known, f"unmirrored layout keys: {set(layout) - known}"


def test_service_names_match_rust(layout):
    assert wire.service_names("{instance}")._asdict() == layout["services"]


def test_request_section_contract_uses_known_codes():
    # The payload order of the client is the order of the field codes.
    codes = [int(spec.field) for spec in wire.REQUEST_SECTIONS]
    assert codes == sorted(codes) == list(range(1, 10))
    assert [s.field.wire_name for s in wire.RESPONSE_SECTIONS] == [
        "ranking_task",
        "ranking_score",
        "picks",
        "diag_mean_variance",
        "diag_effective_sample_size",
        "diag_target_count",
        "compute_device",
        "cross_precision",
        "device_fallback",
    ]


@pytest.mark.parametrize("bad", ["", "../etc", "a/b", "a b", "é", "a\0b", "x" * 65, "a\n"])
def test_instance_names_are_validated(bad):
    with pytest.raises(ValueError, match="instance name"):
        wire.validate_instance_name(bad)


def test_plain_instance_names_are_accepted():
    assert wire.service_names("job-7_a").rank == "amf-selector/job-7_a/rank"
    assert wire.validate_instance_name("x" * 64) == "x" * 64
