"""The simulated Aurora's state machine, every (mode, command) pair, without a pty."""

from __future__ import annotations

import pytest

from hw.ndi.protocol import ReplyReader, parse_command
from hw.ndi.replies import decode_phsr
from hw.ndi.sim_model import ALLOWED_MODES, AuroraModel, Mode, ModelConfig, SimTool, default_tools
from hw.sim.motion import SweepMotion

# Well-formed parameters for each command, so that only the mode decides the answer.
PARAMS = {"INIT": "", "COMM": "50000", "RESET": "0", "VER": "0", "APIREV": "", "BEEP": "1",
          "ECHO": "hi", "GETINFO": "Features.Firmware.Version", "PHSR": "00", "PHINF": "0A0001",
          "PHF": "0A", "PINIT": "0A", "PENA": "0AD", "PDIS": "0A", "PVWR": "0A0000" + "00" * 64,
          "TSTART": "", "TSTOP": "", "BX": "0801", "TX": "0801"}  # fmt: skip


def _reply(model: AuroraModel, text: str, now_ns: int = 0):
    reader = ReplyReader()
    reader.feed(model.handle(parse_command(text.encode()), now_ns).data)
    return reader.next_event()


def _model_in(mode: Mode) -> AuroraModel:
    model = AuroraModel(ModelConfig(tools=default_tools(2)), 0)
    if mode is not Mode.UNINITIALISED:
        _reply(model, "INIT ")
    if mode is Mode.TRACKING:
        for handle in ("0A", "0B"):
            _reply(model, f"PINIT {handle}")
            _reply(model, f"PENA {handle}D")
        _reply(model, "TSTART ")
    assert model.mode is mode
    return model


@pytest.mark.parametrize("mode", list(Mode))
@pytest.mark.parametrize("command", sorted(ALLOWED_MODES))
def test_every_command_in_every_mode(mode: Mode, command: str) -> None:
    model = _model_in(mode)
    reply = _reply(model, f"{command} {PARAMS[command]}")
    if mode in ALLOWED_MODES[command]:
        assert getattr(reply, "code", None) not in (0x0C, 0x10), reply
    elif mode is Mode.TRACKING or Mode.SETUP not in ALLOWED_MODES[command]:
        assert getattr(reply, "code", None) == 0x0C
    else:
        assert getattr(reply, "code", None) == 0x10


def test_unknown_command_and_bad_crc() -> None:
    model = _model_in(Mode.SETUP)
    assert _reply(model, "FOO ").code == 0x01
    assert _reply(model, "INIT:0000").code == 0x04


def test_split_port_and_srom_flow() -> None:
    tools = (SimTool(SweepMotion()), SimTool(SweepMotion(), behind=0, has_srom=False))
    model = AuroraModel(ModelConfig(tools=tools), 0)
    _reply(model, "INIT ")
    assert [e.handle for e in decode_phsr(_reply(model, "PHSR 02").text)] == [0x0A]
    _reply(model, "PINIT 0A")
    assert [e.handle for e in decode_phsr(_reply(model, "PHSR 02").text)] == [0x0B]
    assert _reply(model, "PINIT 0B").code == 0x13
    assert _reply(model, "PVWR 0B0000" + "00" * 64).__class__.__name__ == "Okay"
    assert _reply(model, "PVWR 0B0010" + "00" * 64).code == 0x23  # not a 64-byte boundary
    assert _reply(model, "PINIT 0B").__class__.__name__ == "Okay"
    assert _reply(model, "PENA 0AX").code == 0x07
    assert _reply(model, "PINIT 0F").code == 0x08


def test_tstart_80_resets_the_frame_counter_and_comm_changes_rate() -> None:
    model = _model_in(Mode.SETUP)
    response = model.handle(parse_command(b"COMM 60000"), 0)
    assert response.baud_after == 921600
    assert model.handle(parse_command(b"COMM 90000"), 0).data.startswith(b"ERROR06")
    _reply(model, "PINIT 0A")
    _reply(model, "PENA 0AD")
    _reply(model, "TSTART 80", now_ns=10**9)
    record = model.tracking_reply(10**9 + 3 * 25_000_000 + 1, 0x0801).handles[0]
    assert record.frame == 3
