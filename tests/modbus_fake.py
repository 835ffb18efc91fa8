"""A misbehaving Modbus TCP server for the runtime's fault tests (127.0.0.1, a thread of the test).

It serves holding registers (function codes 3 and 16) and answers the reads numbered in ``faulty``
(0-based count of read requests) with the chosen fault:

* ``malformed``: the reply ``<tid> 00 00 00 02 01 03`` -- function 3 without its byte count and
  data (issue #20: ``00 01 00 00 00 02 01 03`` for transaction 1);
* ``wrong_tid``: a correct reply for another transaction;
* ``oversized``: a correct reply with 4 extra data bytes (byte count and length agree);
* ``trickle``: the correct reply, one byte every ``gap`` seconds.

Every write (u float32 at 2-3, heartbeat int16 at 4) is recorded with its monotonic time.
"""

from __future__ import annotations

import socket
import struct
import threading
import time


class FakeModbus:
    def __init__(self, *, fault: str = "", faulty: range = range(0), gap: float = 0.0, y: float = 500.0):
        self.fault, self.faulty, self.gap = fault, faulty, gap
        self.regs = [0] * 16
        self.regs[0:2] = struct.unpack(">HH", struct.pack(">f", y))
        self.reads = 0
        self.writes: list[tuple[float, float, int]] = []  # (time, u, heartbeat)
        self.connections = 0
        self._srv = socket.create_server(("127.0.0.1", 0))
        self._srv.settimeout(0.2)
        self.port = self._srv.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._srv.close()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except TimeoutError:
                continue
            self.connections += 1
            threading.Thread(target=self._handle, args=(conn,), daemon=True).start()

    @staticmethod
    def _recv(conn: socket.socket, n: int) -> bytes:
        data = b""
        while len(data) < n:
            more = conn.recv(n - len(data))
            if not more:
                raise ConnectionResetError
            data += more
        return data

    def _handle(self, conn: socket.socket) -> None:
        conn.settimeout(5.0)
        try:
            while not self._stop.is_set():
                tid, _proto, length, unit = struct.unpack(">HHHB", self._recv(conn, 7))
                pdu = self._recv(conn, length - 1)
                fc = pdu[0]
                if fc == 3:
                    n_read, self.reads = self.reads, self.reads + 1
                    addr, count = struct.unpack(">HH", pdu[1:5])
                    data = b"".join(struct.pack(">H", r) for r in self.regs[addr : addr + count])
                    fault = self.fault if n_read in self.faulty else ""
                    if fault == "oversized":
                        data += b"\x00" * 4
                    reply = bytes([3, len(data)]) + data
                    frame = struct.pack(">HHHB", tid, 0, len(reply) + 1, unit) + reply
                    if fault == "malformed":
                        frame = struct.pack(">H", tid) + bytes.fromhex("00 00 00 02 01 03")
                    elif fault == "wrong_tid":
                        frame = struct.pack(">H", (tid + 7) & 0xFFFF) + frame[2:]
                    if fault == "trickle":
                        for b in frame:
                            conn.sendall(bytes([b]))
                            time.sleep(self.gap)
                    else:
                        conn.sendall(frame)
                elif fc == 16:
                    addr, count, _nbytes = struct.unpack(">HHB", pdu[1:6])
                    regs = struct.unpack(f">{count}H", pdu[6 : 6 + 2 * count])
                    self.regs[addr : addr + count] = regs
                    u = struct.unpack(">f", struct.pack(">HH", *self.regs[2:4]))[0]
                    hb = struct.unpack(">h", struct.pack(">H", self.regs[4]))[0]
                    self.writes.append((time.monotonic(), u, hb))
                    conn.sendall(struct.pack(">HHHB", tid, 0, 6, unit) + pdu[:5])
                else:
                    conn.sendall(struct.pack(">HHHB", tid, 0, 3, unit) + bytes([fc | 0x80, 1]))
        except OSError:
            pass
        finally:
            conn.close()
