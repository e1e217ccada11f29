"""pyserial URL ``ndisim://PATH?control=FIFO``: the simulator's pty, plus its serial break.

Everything goes through the ordinary POSIX serial port on PATH (termios, select, the kernel's
tty layer); only `send_break`, which a pseudo-terminal cannot carry, is also announced on the
simulator's control FIFO. pyserial finds this module through
``serial.protocol_handler_packages`` (the tracker module registers the package).
"""

from __future__ import annotations

import os
import time
import urllib.parse

import serial


class Serial(serial.Serial):
    """A POSIX serial port whose break reaches `hw.ndi.sim.SimulatedAurora`."""

    _control: str | None = None

    @serial.Serial.port.setter  # type: ignore[attr-defined, untyped-decorator]
    def port(self, value: str | None) -> None:
        if isinstance(value, str) and value.startswith("ndisim://"):
            parsed = urllib.parse.urlsplit(value)
            options = urllib.parse.parse_qs(parsed.query)
            if "control" not in options:
                raise serial.SerialException(f"{value!r}: ndisim:// URLs need ?control=FIFO")
            self._control = options["control"][0]
            value = parsed.path
        serial.Serial.port.__set__(self, value)

    def send_break(self, duration: float = 0.25) -> None:
        if not self.is_open:
            raise serial.PortNotOpenError()
        if self._control is not None:
            try:
                fd = os.open(self._control, os.O_WRONLY | os.O_NONBLOCK)
            except OSError as error:
                raise serial.SerialException(
                    f"cannot signal a break on {self._control}: {error}"
                ) from error
            try:
                os.write(fd, b"break\n")
            finally:
                os.close(fd)
        time.sleep(duration)
