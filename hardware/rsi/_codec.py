"""KUKA RSI XML codec (SPEC Sec. 4.1): the one place where millimetres and degrees exist.

Robot → PC ``<Rob>`` and PC → robot ``<Sen>`` (a Cartesian ``RKorr`` or a joint ``AK``
correction). Inside the program poses are ``(6,)`` arrays
``x, y, z`` in metres and ``A, B, C`` in radians, joints in radians in the mathematical (DH)
sense; on the wire millimetres, degrees and KUKA's axis senses (A1, A4, A6 turn negative).

Parsing is defensive: datagrams are size-capped, anything with a DOCTYPE, entity, CDATA,
comment or processing instruction is refused before the XML parser sees it (no entity
expansion, no external fetches), and every number must be a plain finite decimal. The only
exception that leaves ``parse_rob`` / ``parse_sen`` is ``RsiProtocolError``.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from core.errors import LocatedError

FloatArray = npt.NDArray[np.float64]

MAX_DATAGRAM_BYTES = 8192
"""Far above any real RSI datagram (~0.5–1.5 kB); larger ones are refused unparsed."""
MAX_ESTR_CHARS = 200
IPOC_MAX = 2**63 - 1

_INTEGER = re.compile(rb"^\+?\d{1,19}$")
_POSE_KEYS = ("X", "Y", "Z", "A", "B", "C")
_LEAVES = frozenset({"RIst", "RSol", "AIPos", "ASPos", "Delay", "IPOC", "RKorr", "AK", "EStr"})
_AXIS_KEYS = ("A1", "A2", "A3", "A4", "A5", "A6")
_POSE_SCALE = np.array([1e3, 1e3, 1e3, *(3 * [180.0 / math.pi])])
KUKA_AXIS_SIGN = np.array([-1.0, 1.0, 1.0, -1.0, 1.0, -1.0])
"""KUKA axis value = sign · DH joint angle (A1, A4, A6 turn mathematically negative)."""


class RsiProtocolError(LocatedError, ValueError):
    """A datagram that is not a usable RSI message: ``<element>: problem``."""


@dataclass(frozen=True)
class RobFrame:
    """One robot → PC datagram, in SI. Optional elements are None when the controller's
    configuration does not send them."""

    ipoc: int
    robot_type: str
    actual: FloatArray | None  # RIst (6,) m / rad
    commanded: FloatArray | None  # RSol (6,) m / rad
    joints: FloatArray | None  # AIPos (6,) rad, DH sense
    joint_setpoints: FloatArray | None  # ASPos (6,) rad, DH sense
    delay: int | None  # Delay D: late replies counted by the controller


@dataclass(frozen=True)
class SenFrame:
    """One PC → robot datagram, in SI (the simulated controller reads these). A correction
    element the reply does not carry is None."""

    ipoc: int
    sen_type: str
    correction: FloatArray | None  # RKorr (6,) m / rad
    estr: str | None
    axes: FloatArray | None = None  # AK (6,) rad, a joint correction in the DH sense


def pose_to_mm_deg(pose: FloatArray) -> FloatArray:
    """(6,) m / rad → (6,) mm / deg."""
    return np.asarray(pose, dtype=np.float64) * _POSE_SCALE


def pose_from_mm_deg(values: FloatArray) -> FloatArray:
    """(6,) mm / deg → (6,) m / rad."""
    return np.asarray(values, dtype=np.float64) / _POSE_SCALE


def joints_to_kuka_deg(q: FloatArray) -> FloatArray:
    """(6,) DH joint angles rad → KUKA axis values A1..A6 in degrees."""
    return np.degrees(np.asarray(q, dtype=np.float64)) * KUKA_AXIS_SIGN


def joints_from_kuka_deg(axes_deg: FloatArray) -> FloatArray:
    """KUKA axis values A1..A6 in degrees → (6,) DH joint angles rad."""
    return np.radians(np.asarray(axes_deg, dtype=np.float64) * KUKA_AXIS_SIGN)


def _check_safe(data: bytes, what: str) -> str:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise RsiProtocolError(what, f"expected bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) > MAX_DATAGRAM_BYTES:
        raise RsiProtocolError(
            what, f"datagram of {len(data)} bytes exceeds the {MAX_DATAGRAM_BYTES}-byte limit"
        )
    if not data.strip():
        raise RsiProtocolError(what, "empty datagram")
    body = data.lstrip()
    if body.startswith(b"<?xml"):
        end = body.find(b"?>")
        if end < 0:
            raise RsiProtocolError(what, "unterminated XML declaration")
        body = body[end + 2 :]
    if b"<!" in body:
        raise RsiProtocolError(what, "DOCTYPE, entity, CDATA or comment not allowed")
    if b"<?" in body:
        raise RsiProtocolError(what, "processing instruction not allowed")
    try:
        return body.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RsiProtocolError(what, f"not UTF-8 ({exc.reason} at byte {exc.start})") from None


def _parse_root(data: bytes, tag: str) -> ET.Element:
    text = _check_safe(data, f"<{tag}>")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise RsiProtocolError(f"<{tag}>", f"malformed XML ({exc})") from None
    if root.tag != tag:
        raise RsiProtocolError(f"<{tag}>", f"expected root element <{tag}>, got <{root.tag[:40]}>")
    return root


def _number(el: ET.Element, key: str) -> float:
    raw = el.get(key)
    if raw is None:
        raise RsiProtocolError(f"<{el.tag}>", f"attribute {key} missing")
    # float() alone would also take "nan", "inf", "1_000" and non-ASCII digits
    try:
        if len(raw) > 32 or "_" in raw or not raw.isascii():
            raise ValueError
        value = float(raw)
    except ValueError:
        raise RsiProtocolError(
            f"<{el.tag}>", f"attribute {key}={raw[:40]!r} is not a number"
        ) from None
    if not -1e9 < value < 1e9:  # also false for NaN
        raise RsiProtocolError(
            f"<{el.tag}>", f"attribute {key}={raw[:40]!r} is not a finite number within ±1e9"
        )
    return value


def _integer(raw: str | None, where: str, what: str, upper: int) -> int:
    if raw is None:
        raise RsiProtocolError(where, f"{what} missing")
    b = raw.strip().encode("utf-8", "replace")
    if not _INTEGER.match(b) or int(b) > upper:
        raise RsiProtocolError(where, f"{what} {raw[:40]!r} is not an integer in [0, {upper}]")
    return int(b)


def _children(root: ET.Element) -> dict[str, ET.Element]:
    seen: dict[str, ET.Element] = {}
    for child in root:
        if len(child) and child.tag in _LEAVES:
            raise RsiProtocolError(f"<{root.tag}>", f"<{child.tag}> must not have children")
        if child.tag in seen:
            raise RsiProtocolError(f"<{root.tag}>", f"duplicate <{child.tag[:40]}>")
        seen[child.tag] = child
    return seen


def _vector(el: ET.Element | None, keys: tuple[str, ...]) -> FloatArray | None:
    if el is None:
        return None
    return np.array([_number(el, k) for k in keys])


def _ipoc(children: dict[str, ET.Element], tag: str) -> int:
    el = children.get("IPOC")
    if el is None:
        raise RsiProtocolError(f"<{tag}>", "<IPOC> missing")
    return _integer(el.text, f"<{tag}>", "<IPOC>", IPOC_MAX)


def parse_rob(data: bytes) -> RobFrame:
    """Robot → PC datagram → ``RobFrame`` (SI); raises only ``RsiProtocolError``."""
    try:
        root = _parse_root(data, "Rob")
        ch = _children(root)
        ipoc = _ipoc(ch, "Rob")
        robot_type = (root.get("TYPE") or root.get("Type") or "")[:64]
        rist = _vector(ch.get("RIst"), _POSE_KEYS)
        rsol = _vector(ch.get("RSol"), _POSE_KEYS)
        aipos = _vector(ch.get("AIPos"), _AXIS_KEYS)
        aspos = _vector(ch.get("ASPos"), _AXIS_KEYS)
        delay_el = ch.get("Delay")
        delay = (
            None
            if delay_el is None
            else _integer(delay_el.get("D"), "<Delay>", "attribute D", IPOC_MAX)
        )
    except RsiProtocolError:
        raise
    except Exception as exc:  # the contract: nothing else escapes, whatever the bytes were
        raise RsiProtocolError("<Rob>", f"unreadable datagram ({type(exc).__name__})") from None
    return RobFrame(
        ipoc=ipoc,
        robot_type=robot_type,
        actual=None if rist is None else pose_from_mm_deg(rist),
        commanded=None if rsol is None else pose_from_mm_deg(rsol),
        joints=None if aipos is None else joints_from_kuka_deg(aipos),
        joint_setpoints=None if aspos is None else joints_from_kuka_deg(aspos),
        delay=delay,
    )


def parse_sen(data: bytes) -> SenFrame:
    """PC → robot datagram → ``SenFrame`` (SI); raises only ``RsiProtocolError``."""
    try:
        root = _parse_root(data, "Sen")
        ch = _children(root)
        ipoc = _ipoc(ch, "Sen")
        sen_type = (root.get("Type") or root.get("TYPE") or "")[:64]
        rkorr = _vector(ch.get("RKorr"), _POSE_KEYS)
        ak = _vector(ch.get("AK"), _AXIS_KEYS)
        estr_el = ch.get("EStr")
        estr = None if estr_el is None else (estr_el.text or "")[:MAX_ESTR_CHARS]
    except RsiProtocolError:
        raise
    except Exception as exc:
        raise RsiProtocolError("<Sen>", f"unreadable datagram ({type(exc).__name__})") from None
    return SenFrame(
        ipoc,
        sen_type,
        None if rkorr is None else pose_from_mm_deg(rkorr),
        estr,
        None if ak is None else joints_from_kuka_deg(ak),
    )


def _fmt(values: FloatArray, keys: tuple[str, ...]) -> str:
    return " ".join(f'{k}="{v:.4f}"' for k, v in zip(keys, values, strict=True))


def _clean_estr(text: str) -> str:
    printable = "".join(ch if 32 <= ord(ch) < 127 else " " for ch in text)[:MAX_ESTR_CHARS]
    return printable.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


CORRECTION_TAGS = ("RKorr", "AK")


def build_sen(
    ipoc: int,
    correction: FloatArray,
    sen_type: str,
    estr: str | None = None,
    tag: str = "RKorr",
) -> bytes:
    """PC → robot reply, the received ``ipoc`` echoed unchanged: ``tag`` ``RKorr`` carries
    (6,) X..C in mm / deg, ``AK`` (6,) A1..A6 in KUKA degrees (``joints_to_kuka_deg`` sense)."""
    keys = _POSE_KEYS if tag == "RKorr" else _AXIS_KEYS if tag == "AK" else None
    if keys is None:
        raise ValueError(f"build_sen: tag must be one of {CORRECTION_TAGS}, got {tag!r}")
    estr_xml = "" if estr is None else f"<EStr>{_clean_estr(estr)}</EStr>"
    return (
        f'<Sen Type="{sen_type}">{estr_xml}<{tag} {_fmt(correction, keys)}/>'
        f"<IPOC>{int(ipoc)}</IPOC></Sen>"
    ).encode("ascii")


def build_rob(
    ipoc: int,
    actual: FloatArray,
    commanded: FloatArray,
    joints: FloatArray,
    joint_setpoints: FloatArray,
    delay: int,
    robot_type: str = "KUKA",
) -> bytes:
    """Robot → PC datagram from SI values (the simulated controller's side)."""
    return (
        f'<Rob TYPE="{robot_type}">'
        f"<RIst {_fmt(pose_to_mm_deg(actual), _POSE_KEYS)}/>"
        f"<RSol {_fmt(pose_to_mm_deg(commanded), _POSE_KEYS)}/>"
        f"<AIPos {_fmt(joints_to_kuka_deg(joints), _AXIS_KEYS)}/>"
        f"<ASPos {_fmt(joints_to_kuka_deg(joint_setpoints), _AXIS_KEYS)}/>"
        f'<Delay D="{int(delay)}"/>'
        f"<IPOC>{int(ipoc)}</IPOC></Rob>"
    ).encode("ascii")
