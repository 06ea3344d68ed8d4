"""The compiled codec against its reference: cantools and autosar-e2e, bit for bit.

For every message of every shipped DBC (found through the protocol module's own
listing functions, so a DBC added or moved later is covered without touching this
file): physical values in, bytes out (scaling, rounding of ties, signed signals,
value-table names, the E2E Profile 1 or 4 header); bytes in, values out (ints
and floats of the same type and bits); and frame sequences through a receiver,
result by result, rejected frames and counter state included. Then E2E
Profile 1 alone against autosar-e2e, a generated codec for a DBC with offsets,
integer and negative scales and big-endian signals, and the build's refusal to
go on without a compiler.
"""

from __future__ import annotations

import importlib.util
import math
import sysconfig
from dataclasses import replace
from pathlib import Path
from typing import Any

import e2e.crc
import e2e.p01
import e2e.p04
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from can_bridge.machines import machine_dir
from can_bridge.protocol import available_protocols, load_protocol, secoc
from can_bridge.protocol import compiled as compiled_mod
from can_bridge.protocol.cgen import load_dbc, message_key, unsupported
from can_bridge.protocol.codec import MessageSpec, Receiver, Sender
from hilcan.errors import BuildError, ProtocolError
from plant_fmu import build

SETTINGS = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def protocol_sources() -> list[tuple[str, str | Path]]:
    """``(label, name or path)`` of every plant protocol and every authenticated overlay."""
    out: list[tuple[str, str | Path]] = [(p, p) for p in available_protocols()]
    out += [(f"{p}/secoc", secoc.overlay_path(p)) for p in secoc.secured_plants()]
    # a machine's variant protocols beside its own DBC (the FD plant's classic fallback)
    out += [
        (f"{p}/{d.stem}", d)
        for p in available_protocols()
        for d in sorted(machine_dir(p).glob("*.dbc"))
        if d.name not in (f"{p}.dbc", "secoc.dbc")
    ]
    return out


PROTOCOLS = {label: (load_protocol(src), load_protocol(src, compiled=False))
             for label, src in protocol_sources()}  # fmt: skip
SPECS = [
    (f"{label}:{m.name}", m) for label, (proto, _) in PROTOCOLS.items() for m in proto.messages
]
IDS = [label for label, _ in SPECS]


def reference(spec: MessageSpec) -> MessageSpec:
    """The same message without its compiled codec: cantools and autosar-e2e only."""
    return replace(spec, codec=None)


def typed(signals: Any) -> list[tuple[str, str, object]]:
    """Signals with their types, floats by their bits: equal only if bit-identical."""
    return [
        (k, type(v).__name__, v.hex() if isinstance(v, float) else v)
        for k, v in dict(signals).items()
    ]


def outcome(fn: Any, *args: Any) -> tuple[str, object]:
    try:
        return "ok", fn(*args)
    except ProtocolError as exc:
        return "error", str(exc)


# ---- strategies -----------------------------------------------------------------------


def raw_span(sig: Any) -> tuple[int, int]:
    """Raw values whose physical value lies in the signal's range."""
    a = (sig.minimum - sig.offset) / sig.scale
    b = (sig.maximum - sig.offset) / sig.scale
    return math.ceil(min(a, b)), math.floor(max(a, b))


def in_range_value(sig: Any) -> st.SearchStrategy[object]:
    lo, hi = sig.minimum, sig.maximum
    r_lo, r_hi = raw_span(sig)
    inside = lambda x: lo <= x <= hi  # noqa: E731
    options = [
        st.floats(lo, hi, allow_nan=False),
        st.sampled_from([lo, hi, float(lo), float(hi)]),
        # exact steps and ties half-way between two of them: rounding decides these
        st.integers(r_lo, r_hi).map(lambda r: r * sig.scale + sig.offset).filter(inside),
        st.integers(r_lo, r_hi).map(lambda r: (r + 0.5) * sig.scale + sig.offset).filter(inside),
    ]
    if math.ceil(lo) <= math.floor(hi):
        options.append(st.integers(math.ceil(lo), math.floor(hi)))
    if sig.choices:
        options.append(st.sampled_from([str(v) for v in sig.choices.values()]))
    return st.one_of(options)


def in_range_values(spec: MessageSpec) -> st.SearchStrategy[dict[str, object]]:
    db = spec.db_message
    return st.fixed_dictionaries(
        {n: in_range_value(db.get_signal_by_name(n)) for n in spec.payload_signals}
    )


JUNK = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(2**70), 2**70),
    st.booleans(),
    st.text(max_size=8),
    st.none(),
    st.sampled_from(["ACTIVE", "NEUTRAL", "FAULT", "OK", "NONE"]),
)


@st.composite
def any_values(draw: st.DrawFn, spec: MessageSpec) -> dict[str, object]:
    """Valid values with some replaced by anything, a signal dropped or one added."""
    values = dict(draw(in_range_values(spec)))
    for name in spec.payload_signals:
        if draw(st.booleans()):
            values[name] = draw(JUNK)
    if draw(st.integers(0, 4)) == 0:
        values.pop(draw(st.sampled_from(spec.payload_signals)))
    if draw(st.integers(0, 4)) == 0:
        values[draw(st.sampled_from(["CRC", "Counter", "Bogus"]))] = draw(JUNK)
    return values


def counters(spec: MessageSpec) -> st.SearchStrategy[int]:
    """Alive counters of the message's profile: 0..14 (Profile 1), 0..65535 (Profile 4)."""
    top = spec.e2e.counter_modulus - 1
    return st.one_of(st.integers(0, top), st.sampled_from([0, top]))


@st.composite
def frames(draw: st.DrawFn, spec: MessageSpec) -> tuple[int, object]:
    """A frame of ``spec`` as a receiver may see it: mostly E2E-valid (values anywhere in
    the signals' bits), else corrupted, of another length, another source or PGN, or a
    bytearray or memoryview."""
    if draw(st.booleans()):  # what a sender of in-range values sends
        _, sent = Sender(reference(spec), draw(counters(spec))).encode(draw(in_range_values(spec)))
        data = bytearray(sent)
    elif spec.e2e.number == 4:  # E2E-valid, the signals' and the counter's bits anything
        data = bytearray(draw(st.binary(min_size=spec.dlc, max_size=spec.dlc)))
        e2e.p04.e2e_p04_protect(data, spec.data_id, length=spec.dlc, increment_counter=False)
    else:  # E2E-valid, the signals' bits anything, the counter 15 too
        data = bytearray(draw(st.binary(min_size=spec.dlc, max_size=spec.dlc)))
        data[1] = (data[1] & 0xF0) | draw(st.integers(0, 15))
        e2e.p01.e2e_p01_protect(data, spec.data_id, length=spec.dlc, increment_counter=False)
    kind = draw(st.integers(0, 9))
    if kind == 0:
        data[draw(st.integers(0, spec.dlc - 1))] ^= 1 << draw(st.integers(0, 7))
    elif kind == 1:
        data = data + b"\x00" if draw(st.booleans()) else data[:-1]
    arb_id = spec.arbitration_id
    if kind == 2:
        arb_id = draw(
            st.sampled_from(
                [arb_id ^ 0x01, arb_id ^ 0x100, arb_id ^ (1 << 26), arb_id | (1 << 29), -1]
            )
        )
    wrap = draw(st.sampled_from([bytes, bytes, bytes, bytearray, memoryview]))
    return arb_id, wrap(bytes(data))


# ---- the build found every shipped DBC --------------------------------------------------


def test_every_shipped_message_is_compiled() -> None:
    assert compiled_mod.available(), f"the compiled codec is not built: {compiled_mod.REBUILD_HINT}"
    compiled_keys = {key for _, key in compiled_mod.compiled_messages()}
    missing = [label for label, spec in SPECS if message_key(spec.db_message) not in compiled_keys]
    assert missing == []
    assert all(spec.codec is not None for _, spec in SPECS)
    assert len(SPECS) >= 12  # two plants and the stick cylinder's secured command
    assert {spec.e2e.number for _, spec in SPECS} == {1, 4}  # the FD plant's Profile 4 too
    assert all(unsupported(spec.db_message) is None for _, spec in SPECS)


def test_compiled_false_is_the_reference() -> None:
    for plant in available_protocols():
        proto = load_protocol(plant, compiled=False)
        assert not proto.compiled
        assert all(m.codec is None for m in proto.messages)


# ---- encode -------------------------------------------------------------------------------


@pytest.mark.parametrize(("label", "spec"), SPECS, ids=IDS)
def test_encode_is_bit_identical(label: str, spec: MessageSpec) -> None:
    @SETTINGS
    @given(values=in_range_values(spec), counter=counters(spec))
    def check(values: dict[str, object], counter: int) -> None:
        want = Sender(reference(spec), counter).encode(values)
        assert spec.codec is not None
        got = spec.codec.encode(values, counter)
        assert got is not None, f"{label}: the compiled codec declined {values}"
        assert got == want[1]
        assert Sender(spec, counter).encode(values) == want

    check()


@pytest.mark.parametrize(("label", "spec"), SPECS, ids=IDS)
def test_encode_rejects_what_the_reference_rejects(label: str, spec: MessageSpec) -> None:
    @SETTINGS
    @given(values=any_values(spec), counter=counters(spec))
    def check(values: dict[str, object], counter: int) -> None:
        want = outcome(Sender(reference(spec), counter).encode, values)
        assert outcome(Sender(spec, counter).encode, values) == want

    check()


def test_encode_advances_the_counter_like_the_reference() -> None:
    """Profile 1 wraps 14 -> 0, Profile 4 65535 -> 0, on both paths alike."""
    for number in (1, 4):
        spec = next(s for _, s in SPECS if s.e2e.number == number)
        values = {n: 0 for n in spec.payload_signals}
        start = spec.e2e.counter_modulus - 2
        fast, ref = Sender(spec, start), Sender(reference(spec), start)
        for _ in range(20):
            assert fast.encode(values) == ref.encode(values)
            assert fast.counter == ref.counter
        assert fast.counter == (start + 20) % spec.e2e.counter_modulus  # wrapped


# ---- decode -------------------------------------------------------------------------------


@pytest.mark.parametrize(("label", "spec"), SPECS, ids=IDS)
def test_unpack_is_bit_identical(label: str, spec: MessageSpec) -> None:
    @SETTINGS
    @given(data=st.binary(min_size=spec.dlc, max_size=spec.dlc))
    def check(data: bytes) -> None:
        want = spec.db_message.decode(
            data, decode_choices=False, allow_truncated=False, allow_excess=False
        )
        assert spec.codec is not None
        assert typed(spec.codec.unpack(data)) == typed(want)

    check()
    assert spec.codec.unpack(bytes(spec.dlc + 1)) is None


@pytest.mark.parametrize(("label", "spec"), SPECS, ids=IDS)
def test_receiver_is_the_reference(label: str, spec: MessageSpec) -> None:
    """A frame sequence through the compiled and the reference receiver: equal results,
    signal types and bits included, equal counter state and statistics after; and the
    stateless decode (for traces) of each frame equal too."""
    fast_proto, ref_proto = PROTOCOLS[label.rsplit(":", 1)[0]]

    @SETTINGS
    @given(seq=st.lists(frames(spec), min_size=1, max_size=25), init=st.integers(0, 14))
    def check(seq: list[tuple[int, object]], init: int) -> None:
        fast = Receiver(spec, max_delta_counter_init=init)
        ref = Receiver(reference(spec), max_delta_counter_init=init)
        for arb_id, data in seq:
            got, want = fast.check(arb_id, data), ref.check(arb_id, data)
            assert got == want
            assert typed(got.signals) == typed(want.signals)
            got, want = fast_proto.decode(arb_id, data), ref_proto.decode(arb_id, data)
            assert got == want
            assert typed(got.signals) == typed(want.signals)
        assert (fast.accepted, fast.lost, fast.drops) == (ref.accepted, ref.lost, ref.drops)

    check()


# ---- E2E Profile 1 alone, against autosar-e2e --------------------------------------------

_ccodec = compiled_mod._ccodec


@SETTINGS
@given(data=st.binary(max_size=12), start=st.integers(0, 255), first=st.booleans())
def test_crc8_is_autosar_crc8(data: bytes, start: int, first: bool) -> None:
    assert _ccodec.crc8_j1850(data, start, first) == e2e.crc.calculate_crc8(data, start, first)


@SETTINGS
@given(data=st.binary(min_size=2, max_size=8), data_id=st.integers(0, 0xFFFF))
def test_p01_protect_and_check_are_autosar_e2e(data: bytes, data_id: int) -> None:
    mine, theirs = bytearray(data), bytearray(data)
    _ccodec.p01_protect(mine, data_id)
    e2e.p01.e2e_p01_protect(theirs, data_id, length=len(data), increment_counter=False)
    assert mine == theirs
    for frame in (data, bytes(mine)):
        want = e2e.p01.e2e_p01_check(bytearray(frame), data_id, length=len(frame))
        assert _ccodec.p01_check(frame, data_id) is want


def test_p01_check_refuses_counter_15() -> None:
    frame = bytearray(b"\x00\x0f\x12\x34")
    _ccodec.p01_protect(frame, 0x1234)  # a correct CRC over counter 15
    assert not _ccodec.p01_check(bytes(frame), 0x1234)
    assert not e2e.p01.e2e_p01_check(frame, 0x1234, length=4)


# ---- a generated codec for what the shipped DBCs do not have ------------------------------

ODD_ID = (0x18FF40 << 8 | 0x21) | 0x8000_0000  # 29-bit, as a DBC writes it
ODD_DBC = f"""VERSION ""
NS_ :
BS_:
BU_: ECU
BO_ {ODD_ID} Odd: 8 ECU
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" ECU
 SG_ Counter : 8|4@1+ (1,0) [0|14] "" ECU
 SG_ Mode : 12|4@1+ (1,0) [0|3] "" ECU
 SG_ Gear : 16|4@1- (1,2) [-6|9] "" ECU
 SG_ Temp : 20|12@1- (0.5,-40) [-1000|900] "degC" ECU
 SG_ Rpm : 32|10@1+ (4,100) [100|4192] "rpm" ECU
 SG_ Level : 47|6@0- (2,0.5) [-60|60] "" ECU
 SG_ Flow : 55|12@0+ (-0.25,10) [-1000|10] "l/min" ECU
BA_DEF_ BO_ "E2EDataID" INT 0 65535;
BA_DEF_DEF_ "E2EDataID" 0;
BA_ "E2EDataID" BO_ {ODD_ID} 4660;
VAL_ {ODD_ID} Mode 0 "OFF" 1 "LOW" 2 "HIGH" 3 "MAX" ;
VAL_ {ODD_ID} Gear 0 "PARK" 1 "NEUTRAL" ;
"""


@pytest.fixture(scope="module")
def odd_codec(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, Any]:
    """The codec built from ODD_DBC alone (a module of its own), and its cantools message."""
    folder = tmp_path_factory.mktemp("odd")
    dbc = folder / "odd.dbc"
    dbc.write_text(ODD_DBC, encoding="cp1252")
    lib = build.build_codec(out_dir=folder, dbc_paths=[dbc], dbc_root=folder)
    module_spec = importlib.util.spec_from_file_location("_ccodec", lib)
    assert module_spec is not None
    assert module_spec.loader is not None
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    message = load_dbc(dbc).get_message_by_name("Odd")
    codec = module.lookup(message_key(message))
    assert codec is not None
    return codec, message


def test_odd_layout_has_what_it_is_for(odd_codec: tuple[Any, Any]) -> None:
    _, message = odd_codec
    sigs = {s.name: s for s in message.signals}
    assert sigs["Temp"].offset == -40
    assert sigs["Temp"].is_signed
    assert sigs["Rpm"].conversion.__class__.__name__ == "LinearIntegerConversion"
    assert sigs["Flow"].scale < 0
    assert sigs["Flow"].byte_order == "big_endian"
    assert sigs["Gear"].choices
    assert sigs["Gear"].offset == 2


@SETTINGS
@given(data=st.data(), counter=st.integers(0, 14))
def test_odd_layout_encode_is_bit_identical(
    odd_codec: tuple[Any, Any], data: st.DataObject, counter: int
) -> None:
    codec, message = odd_codec
    names = [s.name for s in message.signals if s.name not in ("CRC", "Counter")]
    values = data.draw(
        st.fixed_dictionaries({n: in_range_value(message.get_signal_by_name(n)) for n in names})
    )
    want = bytearray(message.encode({**values, "CRC": 0, "Counter": counter}, strict=True))
    e2e.p01.e2e_p01_protect(want, 4660, length=8, increment_counter=False)
    assert codec.encode(values, counter) == bytes(want)


@SETTINGS
@given(data=st.binary(min_size=8, max_size=8))
def test_odd_layout_decode_is_bit_identical(odd_codec: tuple[Any, Any], data: bytes) -> None:
    codec, message = odd_codec
    want = message.decode(data, decode_choices=False, allow_truncated=False, allow_excess=False)
    assert typed(codec.unpack(data)) == typed(want)


# ---- the build ------------------------------------------------------------------------------


def test_build_fails_clearly_without_a_compiler(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with pytest.raises(BuildError, match="no C compiler found"):
        build.build_codec(out_dir=tmp_path)
    assert not list(tmp_path.glob("_ccodec*"))


def test_build_fails_clearly_without_python_headers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    paths = {**sysconfig.get_paths(), "include": str(tmp_path)}
    monkeypatch.setattr(build.sysconfig, "get_paths", lambda: paths)
    with pytest.raises(BuildError, match=r"Python\.h not found"):
        build.build_codec(out_dir=tmp_path)


def test_build_finds_dbcs_by_glob(tmp_path: Path) -> None:
    """The generator's file list is every *.dbc below can_bridge/, however deep."""
    from can_bridge.protocol import cgen

    (tmp_path / "machines" / "x").mkdir(parents=True)
    (tmp_path / "machines" / "x" / "x.dbc").write_text(ODD_DBC)
    (tmp_path / "y.dbc").write_text(ODD_DBC)
    assert cgen.dbc_files(tmp_path) == sorted(
        [tmp_path / "machines" / "x" / "x.dbc", tmp_path / "y.dbc"]
    )
    shipped = {p.resolve() for p in cgen.dbc_files(build.CODEC_DBC_ROOT)}
    for _, proto in PROTOCOLS.values():
        assert proto.path.resolve() in shipped


def test_without_the_module_cantools_answers_and_says_so(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """A checkout that was never built: one warning naming the fix, every frame on cantools,
    and the frames are the same."""
    monkeypatch.setattr(compiled_mod, "_ccodec", None)
    monkeypatch.setattr(compiled_mod, "_warned", False)
    plant = available_protocols()[0]
    with caplog.at_level("WARNING", logger=compiled_mod.__name__):
        proto = load_protocol(plant)
        load_protocol(plant)
    assert not proto.compiled
    assert all(m.codec is None for m in proto.messages)
    warnings = [r for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1
    assert "pip install -e ." in warnings[0].getMessage()
    spec = proto.messages[0]
    values = {n: 0 for n in spec.payload_signals}
    compiled_spec = PROTOCOLS[plant][0].message(spec.name)
    assert Sender(spec).encode(values) == Sender(compiled_spec).encode(values)
