"""What SerialLine says when a request fails: the count of tries, and no promise of one more."""

from __future__ import annotations

import logging
import math

import pytest

from labflow import clock as clocks
from labflow.serialio import LineError, SerialLine


def _request(port: str, retries: int) -> str:
    async def main() -> str:
        line = SerialLine(port, "probe", timeout_s=0.5, retries=retries, boot_s=0)
        await line.open()
        try:
            return await line.request("MEAS?", accept=lambda r: r.startswith("R="))
        finally:
            await line.close()

    return clocks.SimClock(math.inf).run(main)


def test_one_try_reads_one_try_and_warns_of_no_retry(labflow_expect_serial, caplog):
    peer = labflow_expect_serial([(b"MEAS?\n", b"R?1.5 T=2\n")])
    with caplog.at_level(logging.WARNING, "labflow.serial"), \
            pytest.raises(LineError, match=r"unexpected reply 'R\?1\.5 T=2' \(1 try\)$"):
        _request(peer.port, retries=0)
    peer.verify()
    assert "trying again" not in caplog.text


def test_a_timeout_warns_once_per_retry_and_not_before_the_last_failure(labflow_expect_serial,
                                                                       caplog):
    peer = labflow_expect_serial([(b"MEAS?\n", None)] * 2, needs_reply=lambda sent: False)
    with caplog.at_level(logging.WARNING, "labflow.serial"), \
            pytest.raises(LineError, match=r"no answer within 0\.5 s \(2 tries\)$"):
        _request(peer.port, retries=1)
    peer.verify()
    assert caplog.text.count("trying again") == 1
