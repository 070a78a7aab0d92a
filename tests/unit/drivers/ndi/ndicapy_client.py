"""An independent Combined API client for the fidelity tests: NDI's public ndicapi (module ndicapy).

Run as a child process (ndicapy holds the GIL while it blocks on I/O, so it cannot share a process
with the emulator's threads). It follows scikit-surgerynditracker's sequence, prints one JSON object a
line and exits non-zero on any error:

    python ndicapy_client.py tcp HOST:PORT ROM [ROM...]     (ndiOpenNetwork, as for a Vega)
    python ndicapy_client.py serial /dev/pts/N ROM [ROM...] (ndiProbe + ndiOpen + COMM 115200)
"""

from __future__ import annotations

import json
import struct
import sys
import time

import ndicapy as ndi


def emit(**fields: object) -> None:
    print(json.dumps(fields), flush=True)


def main(argv: list[str]) -> int:
    mode, target, roms = argv[0], argv[1], argv[2:]
    if mode == "tcp":
        host, _, port = target.rpartition(":")
        dev = ndi.ndiOpenNetwork(host, int(port))
    else:
        emit(step="probe", result=int(ndi.ndiProbe(target)))
        dev = ndi.ndiOpen(target)
    if dev is None:
        emit(step="open", error="ndiOpen returned None")
        return 1
    emit(step="INIT", reply=ndi.ndiCommand(dev, "INIT:"))
    if mode != "tcp":
        reply = ndi.ndiCommand(dev, "COMM:%d%03d%d", ndi.NDI_115200, ndi.NDI_8N1, ndi.NDI_NOHANDSHAKE)
        emit(step="COMM", reply=reply)
    ndi.ndiCommand(dev, "PHSR:01")
    for i in range(ndi.ndiGetPHSRNumberOfHandles(dev)):
        ndi.ndiCommand(dev, f"PHF:{ndi.ndiGetPHSRHandle(dev, i):02X}")
    handles = []
    for rom in roms:
        ndi.ndiCommand(dev, "PHRQ:*********1****")
        handle = ndi.ndiGetPHRQHandle(dev)
        if ndi.ndiPVWRFromFile(dev, handle, rom) != 0:
            emit(step="PVWR", error=f"ndiPVWRFromFile failed for {rom}")
            return 1
        handles.append(handle)
    ndi.ndiCommand(dev, "PHSR:02")
    for i in range(ndi.ndiGetPHSRNumberOfHandles(dev)):
        ndi.ndiCommand(dev, f"PINIT:{ndi.ndiGetPHSRHandle(dev, i):02X}")
    ndi.ndiCommand(dev, "PHSR:03")
    for i in range(ndi.ndiGetPHSRNumberOfHandles(dev)):
        ndi.ndiCommand(dev, f"PENA:{ndi.ndiGetPHSRHandle(dev, i):02X}D")
    emit(step="VER", reply=ndi.ndiCommand(dev, "VER:0"))
    emit(step="TSTART", reply=ndi.ndiCommand(dev, "TSTART:"))
    for command, get_frame, get_transform in (
        ("BX:0801", ndi.ndiGetBXFrame, ndi.ndiGetBXTransform),
        ("TX:0801", ndi.ndiGetTXFrame, ndi.ndiGetTXTransform),
    ):
        for _ in range(3):
            time.sleep(0.02)
            decode_error = False
            try:
                ndi.ndiCommand(dev, command)
            except UnicodeDecodeError:
                # ndicapy turns the raw BX reply into a str; a body length byte >= 0x80 (3+ tools)
                # is not UTF-8. The C library has parsed the reply by then (SKS issues #17, #53).
                decode_error = True
            for handle in handles:
                port = struct.pack(">B", handle)
                transform = get_transform(dev, port)
                emit(
                    step=command[:2],
                    handle=handle,
                    frame=int(get_frame(dev, port)),
                    decode_error=decode_error,
                    transform=transform if isinstance(transform, str) else list(transform),
                )
    emit(step="TSTOP", reply=ndi.ndiCommand(dev, "TSTOP:"))
    if mode == "tcp":
        ndi.ndiCloseNetwork(dev)
    else:
        ndi.ndiClose(dev)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
