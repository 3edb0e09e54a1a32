"""The shipped controller files (hardware/rsi/kuka) against the codec, the responder and the
default settings: a controller configured with them reads what the PC sends, and the PC reads
what it sends."""

import importlib.resources
import math
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from core.frames import matrix_to_abc
from core.kinematics import R_FLANGE_RACKET
from core.safety import SafetyEnvelope
from core.settings import Settings
from hardware.rsi import InProcessTransport, RsiResponder, joints_to_kuka_deg, parse_rob
from hardware.sim import SimKukaController

KUKA = importlib.resources.files("hardware.rsi") / "kuka"
VARIANTS = [(gen, corr) for gen in ("krc4", "krc2") for corr in ("cartesian", "joint")]
S = Settings()
RSI = S.robot.rsi
# what a DEF_ element of SEND puts on the wire: the element and its attributes
SENT = {
    "DEF_RIst": ("RIst", "XYZABC"),
    "DEF_RSol": ("RSol", "XYZABC"),
    "DEF_AIPos": ("AIPos", ("A1", "A2", "A3", "A4", "A5", "A6")),
    "DEF_ASPos": ("ASPos", ("A1", "A2", "A3", "A4", "A5", "A6")),
    "DEF_Delay": ("Delay", ("D",)),
}


def _settings(gen: str, corr: str) -> Settings:
    rsi = RSI.model_copy(update={"correction": corr, "cycle_ms": 4 if gen == "krc4" else 12})
    return S.model_copy(update={"robot": S.robot.model_copy(update={"rsi": rsi})})


def _ethernet(gen: str, corr: str) -> ET.Element:
    return ET.fromstring((KUKA / gen / f"juggler_ethernet_{corr}.xml").read_text())


def _rob_from_send(root: ET.Element) -> bytes:
    """A <Rob> datagram carrying exactly what the configuration's SEND lists (plus IPOC)."""
    parts = []
    for el in root.find("SEND/ELEMENTS"):
        assert el.get("INDX") == "INTERNAL", el.attrib
        tag, keys = SENT[el.get("TAG")]
        attrs = " ".join(f'{k}="{1.5 * (i + 1):.4f}"' for i, k in enumerate(keys))
        if tag == "Delay":
            attrs = 'D="3"'
        parts.append(f"<{tag} {attrs}/>")
    return f'<Rob TYPE="KUKA">{"".join(parts)}<IPOC>123456</IPOC></Rob>'.encode()


def _received(root: ET.Element) -> set[tuple[str, str | None]]:
    """(element, attribute) pairs the controller reads from a reply (None: the text)."""
    out = set()
    for el in root.find("RECEIVE/ELEMENTS"):
        tag = el.get("TAG")
        if tag == "DEF_EStr":
            assert (el.get("TYPE"), el.get("INDX")) == ("STRING", "INTERNAL")
            out.add(("EStr", None))
            continue
        name, _, attr = tag.partition(".")
        assert el.get("TYPE") == "DOUBLE" and el.get("HOLDON") == "1", el.attrib
        out.add((name, attr))
    return out


@pytest.mark.parametrize(("gen", "corr"), VARIANTS)
def test_ethernet_configuration_matches_codec_responder_and_settings(gen, corr):
    root = _ethernet(gen, corr)
    config = root.find("CONFIG")
    assert config.findtext("SENTYPE") == RSI.sen_type
    assert int(config.findtext("PORT")) == RSI.listen_port
    assert config.findtext("ONLYSEND") == "FALSE"
    if gen == "krc2":
        assert config.findtext("PROTOCOL") == "UDP"
    # what it sends, the codec reads: every listed element, none left out
    frame = parse_rob(_rob_from_send(root))
    assert frame.ipoc == 123456 and frame.delay == 3
    for value in (frame.actual, frame.commanded, frame.joints, frame.joint_setpoints):
        assert value is not None
    # what it receives is what the responder writes in this correction mode, element by
    # element (with an e-stop latched, so that EStr is there too)
    s = _settings(gen, corr)
    responder = RsiResponder(s, InProcessTransport(encode=True))
    responder.start()
    responder.publish(SafetyEnvelope(s).home)
    responder.estop("test")
    controller = SimKukaController(s, np.random.default_rng(0))
    reply = ET.fromstring(responder.handle(controller.step(0.0), 0.0, ("robot", 1)))
    assert reply.tag == "Sen" and reply.get("Type") == RSI.sen_type
    written = {("EStr", None)} if reply.find("EStr") is not None else set()
    for child in reply:
        if child.tag not in ("IPOC", "EStr"):
            written |= {(child.tag, attr) for attr in child.attrib}
    assert written == _received(root)
    indices = sorted(
        int(el.get("INDX")) for el in root.find("RECEIVE/ELEMENTS") if el.get("INDX").isdigit()
    )
    assert indices == [1, 2, 3, 4, 5, 6]


def _parameters(obj: ET.Element) -> dict[str, float]:
    return {p.get("Name"): p.get("ParamValue") for p in obj.find("Parameters")}


@pytest.mark.parametrize("corr", ["cartesian", "joint"])
def test_krc4_rsi_context_wires_the_ethernet_object_within_the_settings(corr):
    root = ET.fromstring((KUKA / "krc4" / f"juggler_{corr}.rsi.xml").read_text())
    objects = {o.get("ObjType"): o for o in root.iter("RSIObject")}
    eth = _parameters(objects["ETHERNET"])
    assert eth["ConfigFile"] == f"juggler_ethernet_{corr}.xml"
    assert int(eth["Timeout"]) == RSI.timeout_cycles
    assert int(eth["Precision"]) == 4  # the decimals the codec writes and reads
    corr_obj = objects["POSCORR" if corr == "cartesian" else "AXISCORR"]
    wires = [
        (int(i.get("InIdx")), i.get("OutObjID"), int(i.get("OutIdx")))
        for i in corr_obj.iter("Input")
    ]
    eth_id = objects["ETHERNET"].get("ObjID")
    assert wires == [(k, eth_id, k) for k in range(1, 7)]  # RECEIVE's INDX 1..6, in order
    p = {k: float(v) for k, v in _parameters(corr_obj).items()}
    if corr == "cartesian":
        for axis in "XYZ":
            assert -p[f"LowerLim{axis}"] >= RSI.max_total_correction_mm
            assert p[f"UpperLim{axis}"] >= RSI.max_total_correction_mm
        assert p["MaxRotAngle"] >= RSI.max_total_correction_deg
        assert p["RefCorrSys"] == 1  # BASE
        mon = {k: float(v) for k, v in _parameters(objects["POSCORRMON"]).items()}
        # the monitor only catches what POSCORR failed to clamp
        assert mon["MaxTrans"] >= math.sqrt(3) * p["UpperLimX"]
        assert mon["MaxRotAngle"] >= math.sqrt(3) * p["MaxRotAngle"]
    else:
        mon = {k: float(v) for k, v in _parameters(objects["AXISCORRMON"]).items()}
        for i, limit in enumerate(RSI.max_axis_correction_deg, 1):
            assert -p[f"LowerLimA{i}"] >= limit and p[f"UpperLimA{i}"] >= limit
            assert mon[f"MaxA{i}"] >= p[f"UpperLimA{i}"]


def _krl(gen: str, corr: str) -> str:
    return (KUKA / gen / f"juggler_{corr}.src").read_text()


def _frame(text: str, kind: str) -> dict[str, float]:
    body = re.search(r"\{" + kind + r":([^}]*)\}", text).group(1)
    return {k: float(v) for k, v in re.findall(r"(\w+)\s+(-?[\d.]+)", body)}


@pytest.mark.parametrize(("gen", "corr"), VARIANTS)
def test_krl_program_starts_at_home_with_the_racket_tool(gen, corr):
    text = _krl(gen, corr)
    assert re.search(rf"^DEF juggler_{corr}\( \)$", text, re.M)
    home = joints_to_kuka_deg(SafetyEnvelope(S).home.joints)  # the envelope's home solution
    ptp = [_frame(line, "AXIS") for line in text.splitlines() if line.startswith("PTP {AXIS:")]
    assert len(ptp) == 2  # to home before RSI, back home after
    for axes in ptp:
        np.testing.assert_allclose([axes[f"A{i}"] for i in range(1, 7)], home, atol=1e-3)
    tool = _frame(text.split("$TOOL =", 1)[1], "FRAME")
    assert (tool["X"], tool["Y"]) == (0.0, 0.0)
    assert tool["Z"] == pytest.approx(S.robot.tool_offset_m * 1e3)
    np.testing.assert_allclose(
        [tool["A"], tool["B"], tool["C"]], np.degrees(matrix_to_abc(R_FLANGE_RACKET)), atol=1e-9
    )
    assert all(v == 0.0 for v in _frame(text.split("$BASE =", 1)[1], "FRAME").values())


@pytest.mark.parametrize("corr", ["cartesian", "joint"])
def test_krc4_program_switches_the_context_on_in_the_set_mode_and_cycle(corr):
    text = _krl("krc4", corr)
    assert f'RSI_CREATE("juggler_{corr}.rsi", CONTID, TRUE)' in text
    assert "RSI_ON(#ABSOLUTE, #IPO_FAST)" in text  # correction_mode absolute, 4 ms
    assert RSI.correction_mode == "absolute"
    assert text.index("RSI_ON(") < text.index("RSI_MOVECORR()") < text.index("RSI_OFF()")


@pytest.mark.parametrize("corr", ["cartesian", "joint"])
def test_krc2_program_builds_the_objects_within_the_settings(corr):
    text = _krl("krc2", corr)
    assert f'ST_ETHERNET(hEth, 0, "juggler_ethernet_{corr}.xml")' in text
    assert re.search(r"ST_SETPARAM\(hEth, eERXmaxLatePackages, (\d+)\)", text).group(1) == str(
        RSI.timeout_cycles
    )
    assert "ST_SETPARAM(hEth, eERXFastCycle, 0)" in text  # the 12 ms cycle
    lower = {int(i): float(v) for i, v in re.findall(r"^lower\[(\d)\] = (-?[\d.]+)", text, re.M)}
    upper = {int(i): float(v) for i, v in re.findall(r"^upper\[(\d)\] = (-?[\d.]+)", text, re.M)}
    if corr == "joint":
        assert "ST_AXISCORR(hCorr, 0)" in text and "ST_SETPARAM(hCorr, 1, 0)" in text  # absolute
        limits = RSI.max_axis_correction_deg
    else:
        assert "ST_PATHCORR(hCorr, 0)" in text and "ST_ON1(#BASE, 1)" in text
        limits = (*3 * [RSI.max_total_correction_mm], *3 * [RSI.max_total_correction_deg])
    for i, limit in enumerate(limits, 1):
        assert -lower[i] >= limit and upper[i] >= limit
    assert "ST_NEWLINK(hEth, i, hCorr, i)" in text  # RECEIVE's INDX 1..6 to the inputs 1..6
    assert text.index("ST_ON") < text.index("ST_SKIPSENS()") < text.index("ST_OFF()")
