"""PLY files that are cut short: the header promises more data than the file holds.

Open3D reads such a file with a warning ("Read PLY failed") yet returns as many points as
the header announces, so a truncated download or an interrupted copy would enter a run as
a cloud of made-up points. This check reads only the header and compares the size the body
must have at least with the size it has.
"""
from __future__ import annotations

from pathlib import Path

PLY_TYPE_BYTES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2,
                  "int16": 2, "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4,
                  "float": 4, "float32": 4, "double": 8, "float64": 8}
MAX_HEADER_BYTES = 1 << 16


def _header(path: Path) -> tuple[str, list[tuple[str, int, int]], int] | None:
    """(format, [(element, count, least bytes per item)], header length), or None when the
    file is not a PLY file with a complete header (left to the reader's own error)."""
    with open(path, "rb") as stream:
        head = stream.read(MAX_HEADER_BYTES)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return None
    newline = head.find(b"\n", end)
    if newline < 0:
        return None
    fmt, elements = "ascii", []
    for line in head[:end].decode("ascii", errors="replace").splitlines():
        words = line.split()
        if words[:1] == ["format"] and len(words) > 1:
            fmt = words[1]
        elif words[:1] == ["element"] and len(words) == 3 and words[2].isdigit():
            elements.append([words[1], int(words[2]), 0])
        elif words[:1] == ["property"] and len(words) > 2 and elements:
            # a list property needs at least its count; a scalar its type's bytes
            stored = words[2] if words[1] == "list" else words[1]
            elements[-1][2] += PLY_TYPE_BYTES.get(stored, 0)
    return fmt, [tuple(e) for e in elements], newline + 1


def check_ply_complete(path: str | Path) -> None:
    """ValueError naming the file if its body is shorter than its header promises."""
    path = Path(path)
    if path.suffix.lower() != ".ply":
        return
    header = _header(path)
    if header is None:
        return
    fmt, elements, header_bytes = header
    body = path.stat().st_size - header_bytes
    if fmt == "ascii":
        with open(path, "rb") as stream:
            stream.seek(header_bytes)
            have = sum(1 for line in stream if line.strip())
        need = sum(count for _, count, _ in elements)
        what = f"{have} of {need} data lines"
    else:
        need = sum(count * least for _, count, least in elements)
        have = body
        what = f"{have} bytes of data where its header needs at least {need}"
    if have < need:
        counts = ", ".join(f"{count} {name}(s)" for name, count, _ in elements)
        raise ValueError(f"{path} is cut short: its header announces {counts} but the file "
                         f"holds {what}; copy or export the file again")
