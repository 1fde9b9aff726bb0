#!/usr/bin/env python3
"""Three level sensors emulated with python3-pymodbus (a Modbus implementation nobody here wrote):
unit ids 11, 12, 13; input registers 0-1 level float32 high word first, IR 2 status, IR 3 counter.
Sensor 13 reports a sensor fault (status bit 0). Prints the TCP port, then serves until killed."""
import socket
import struct
import sys
import threading
import time

from pymodbus.datastore import ModbusSequentialDataBlock, ModbusServerContext, ModbusSlaveContext
from pymodbus.server import StartTcpServer

LEVELS = {11: 0.80, 12: 0.75, 13: 0.70}
STATUS = {11: 0, 12: 0, 13: 1}


def regs(level, status, counter):
    hi, lo = struct.unpack(">HH", struct.pack(">f", level))
    return [hi, lo, status, counter & 0xFFFF]


def main():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    slaves = {u: ModbusSlaveContext(ir=ModbusSequentialDataBlock(0, regs(LEVELS[u], STATUS[u], 0)), zero_mode=True)
              for u in LEVELS}
    ctx = ModbusServerContext(slaves=slaves, single=False)

    def tick():
        n = 0
        while True:
            n += 1
            for u in LEVELS:
                ctx[u].setValues(4, 0, regs(LEVELS[u] + 0.001 * (n % 5), STATUS[u], n))
            time.sleep(0.05)

    threading.Thread(target=tick, daemon=True).start()
    print(port, flush=True)
    StartTcpServer(context=ctx, address=("127.0.0.1", port))


if __name__ == "__main__":
    sys.exit(main())
