"""labflow.testing: the expected-protocol peers catch every kind of mismatch on a real wire,
and a session recorded against the simulated lab replays exactly."""

from __future__ import annotations

import json

import pytest

from labflow import clock as clocks
from labflow.testing.record import Recorder, exchanges
from labflow.testing.wire import ExpectedSCPI, ExpectedSerial, ProtocolMismatch, load_script

ID = (b"ID?\n", b"ID LABFLOW-LEDS 1.0 CHANNELS 4\n")


def open_leds(port: str) -> None:
    """The LED board driver's opening, against whatever serves ``port``."""
    from labflow_leds.board import LedBoard

    async def main() -> None:
        board = LedBoard(port, timeout_s=0.3, retries=0, settle_s=0)
        await board.open()
        await board.set(2, 1.0)
        await board.line.close()

    clocks.RealClock().run(main)


def ask_scpi(resource: str, *queries: str) -> list[str]:
    import pyvisa

    rm = pyvisa.ResourceManager("@py")
    inst = rm.open_resource(resource, read_termination="\n", write_termination="\n",
                            timeout=300)
    try:
        return [inst.query(q) for q in queries]
    finally:
        inst.close()


LEDS = [ID, (b"OFF ALL\n", b"OK\n"), (b"LEVEL 2 255\n", b"OK\n"), (b"ON 2\n", b"OK\n")]


def test_a_matching_serial_session_passes(labflow_expect_serial):
    peer = labflow_expect_serial(LEDS)
    open_leds(peer.port)
    peer.verify()


def test_a_wrong_byte_is_caught_and_named():
    script = [ID, (b"OFF ALL\n", b"OK\n"), (b"LEVEL 2 254\n", b"OK\n"), (b"ON 2\n", b"OK\n")]
    with ExpectedSerial(script) as peer:
        with pytest.raises(Exception, match="no answer"):  # the peer stops answering
            open_leds(peer.port)
        with pytest.raises(ProtocolMismatch, match=r"exchange 3: expected b'LEVEL 2 254\\n'.*"
                           r"first difference at byte 10"):
            peer.verify()


def test_a_missing_reply_is_caught():
    with ExpectedSerial([ID, (b"OFF ALL\n", None)]) as peer:
        with pytest.raises(Exception, match="no answer"):
            open_leds(peer.port)
        with pytest.raises(ProtocolMismatch, match="exchange 2: b'OFF ALL.*missing reply"):
            peer.verify()


def test_leftover_exchanges_are_caught():
    with ExpectedSerial([*LEDS, (b"OFF ALL\n", b"OK\n")]) as peer:
        open_leds(peer.port)
        with pytest.raises(ProtocolMismatch, match="1 scripted exchange.*left over.*exchange 5"):
            peer.verify(timeout_s=0.3)


def test_bytes_beyond_the_script_are_caught():
    with ExpectedSerial(LEDS[:2]) as peer:
        with pytest.raises(Exception, match="no answer"):
            open_leds(peer.port)
        with pytest.raises(ProtocolMismatch, match="unexpected bytes after the script's 2"):
            peer.verify()


def test_scpi_queries_need_replies_and_commands_do_not():
    script = [(b"*IDN?\n", b"ACME\n"), (b":OUTP OFF\n", None), (b":MEAS:CURR?\n", None)]
    with ExpectedSCPI(script) as peer:
        with pytest.raises(Exception, match="(?i)timeout"):
            ask_scpi(peer.resource, "*IDN?", ":OUTP OFF;:MEAS:CURR?")
        with pytest.raises(ProtocolMismatch, match=r"scpi: exchange 2: expected b':OUTP OFF\\n'"):
            peer.verify()
    with ExpectedSCPI(script) as peer:
        import pyvisa

        rm = pyvisa.ResourceManager("@py")
        inst = rm.open_resource(peer.resource, read_termination="\n", write_termination="\n",
                                timeout=300)
        assert inst.query("*IDN?") == "ACME"
        inst.write(":OUTP OFF")
        with pytest.raises(pyvisa.errors.VisaIOError):
            inst.query(":MEAS:CURR?")
        inst.close()
        with pytest.raises(ProtocolMismatch, match="exchange 3: b':MEAS:CURR.*missing reply"):
            peer.verify()


def test_scpi_leftovers_are_caught():
    with ExpectedSCPI([(b"*IDN?\n", b"ACME\n"), (b":OUTP OFF\n", None)]) as peer:
        assert ask_scpi(peer.resource, "*IDN?") == ["ACME"]
        with pytest.raises(ProtocolMismatch, match=r"left over.*exchange 2, b':OUTP OFF\\n'"):
            peer.verify(timeout_s=0.3)


def test_sessions_split_into_exchanges():
    events = [("answered", b"start\n"), ("sent", b"M115\nG28"), ("sent", b"\n"),
              ("answered", b"ok\n"), ("answered", b"echo\n"), ("sent", b"M400\n")]
    assert exchanges(events) == [(b"", b"start\n"), (b"M115\n", None),
                                 (b"G28\n", b"ok\necho\n"), (b"M400\n", None)]


def test_a_recorded_simulator_session_replays_and_a_changed_driver_fails(tmp_path,
                                                                         labflow_sim_lab):
    from labflow_keithley.driver import Keithley2400

    async def sweep(resource: str, top: float):
        async with Keithley2400(resource, mode="point", timeout_s=1.0, retries=0) as meter:
            return await meter.sweep([0.0, top])

    path = tmp_path / "keithley.json"
    with Recorder.visa(labflow_sim_lab.addresses["keithley"]) as rec:
        live = clocks.RealClock().run(lambda: sweep(rec.resource, 1.0))
    rec.save(path)
    assert json.loads(path.read_text())["protocol"] == "scpi"
    script = load_script(path)
    assert script[0][0] == b"*IDN?\n" and b"KEITHLEY" in script[0][1]
    with ExpectedSCPI(script) as peer:
        replayed = clocks.RealClock().run(lambda: sweep(peer.resource, 1.0))
    assert replayed.tolist() == live.tolist()  # the recorded answers, byte for byte
    with ExpectedSCPI(script) as peer:
        with pytest.raises(Exception):  # noqa: B017 - the driver's own timeout, whatever it is
            clocks.RealClock().run(lambda: sweep(peer.resource, 2.0))
        with pytest.raises(ProtocolMismatch, match=r"expected b':SOUR:VOLT 1\\n'"):
            peer.verify()


def test_a_serial_session_records_through_a_pty(labflow_sim_lab, labflow_recorder):
    rec = labflow_recorder.serial(labflow_sim_lab.addresses["leds"])
    rec.discard(quiet_s=0.3)  # opening the port may boot the board: not the driver's session
    open_leds(rec.port)
    script = rec.script()
    assert [s for s, _ in script] == [s for s, _ in LEDS]
    assert script[0][1].startswith(b"ID ") and script[1][1] == b"OK\n"
    with ExpectedSerial(script) as peer:
        open_leds(peer.port)


@pytest.mark.labflow_sim_lab(seed=2, slide={"rows": 2, "cols": 3})
def test_the_lab_fixture_takes_its_params_from_a_marker(labflow_sim_lab):
    async def films():
        return sorted(f.id for f in labflow_sim_lab.lab.slide.film_set().films)

    assert labflow_sim_lab.call(films) == ["A1", "A2", "A3", "B1", "B2", "B3"]
    assert labflow_sim_lab.lab.slide.config.seed == 2
    assert labflow_sim_lab.addresses["keithley"].startswith("TCPIP::127.0.0.1::")
