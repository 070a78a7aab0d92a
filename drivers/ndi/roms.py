"""Stand-in tool definition (.rom) files for the emulator and the tests.

A real .rom is NDI's binary tool definition (marker geometry, face normals, firing sequence); its layout
is not public. These files only share what a Combined API client and the emulator can see: the `NDI\\0`
magic the device checks on PVWR, the usual size (752 bytes) and a `SEEDLOC-EMU:<name>` tag that lets the
emulator know which emulated tool (probe, reference, ...) a port handle was loaded with. A real tracker
would reject them as tool definitions; a real .rom loaded into the emulator is tracked as the next
unassigned emulated tool, in loading order.
"""

from __future__ import annotations

ROM_MAGIC = b"NDI\x00"
ROM_SIZE = 752
_TAG = b"SEEDLOC-EMU:"
_TAG_OFFSET = 16


def make_rom(tool: str) -> bytes:
    """A 752-byte stand-in .rom for the emulated tool `tool` (e.g. "probe", "reference")."""
    name = tool.encode("ascii")
    if not name or len(name) > 32 or b"\x00" in name:
        raise ValueError(f"tool name {tool!r} must be 1..32 ASCII characters")
    body = bytearray(ROM_SIZE)
    body[0:4] = ROM_MAGIC
    tag = _TAG + name + b"\x00"
    body[_TAG_OFFSET : _TAG_OFFSET + len(tag)] = tag
    return bytes(body)


def rom_tool_name(data: bytes) -> str | None:
    """The emulated tool a definition names, or None for a file without the tag (e.g. a real .rom)."""
    start = _TAG_OFFSET + len(_TAG)
    if data[_TAG_OFFSET:start] != _TAG:
        return None
    end = data.find(b"\x00", start, start + 33)
    if end <= start:
        return None
    try:
        return data[start:end].decode("ascii")
    except UnicodeDecodeError:
        return None
