"""Camera values as site TOML: a `[[nodes.cameras]]` block, or merged into a site file's text in place.

`merge_camera` edits the block whose ``id = "<camera id>"`` line it finds:
each given key's line is replaced (its comment kept) or added at the block's
end; every other line and comment of the file stays as it was.
"""

from __future__ import annotations

import re


def fmt(value) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(fmt(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(round(value, 9))
    return str(value)


def camera_block(camera_id: str, values: dict) -> str:
    lines = ["[[nodes.cameras]]", f"id = {fmt(camera_id)}"]
    lines += [f"{k} = {fmt(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def merge_camera(text: str, camera_id: str, values: dict) -> str:
    """The site text with the camera's keys set (ValueError if no block has that id)."""
    lines = text.splitlines(keepends=True)
    id_re = re.compile(r'^\s*id\s*=\s*"' + re.escape(camera_id) + r'"\s*(#.*)?$')
    start = next((i for i, line in enumerate(lines) if id_re.match(line.rstrip("\n"))), None)
    if start is None:
        raise ValueError(f"no camera block with id = {camera_id!r} in the site file")
    header = next(i for i in range(start, -1, -1) if lines[i].lstrip().startswith("["))
    end = next((i for i in range(start + 1, len(lines)) if lines[i].lstrip().startswith("[")), len(lines))
    todo = dict(values)
    for i in range(header + 1, end):
        m = re.match(r"^(\s*)([A-Za-z0-9_]+)(\s*=\s*)([^#\n]*?)(\s*#.*)?(\n?)$", lines[i])
        if m and m.group(2) in todo:
            lines[i] = f"{m.group(1)}{m.group(2)}{m.group(3)}{fmt(todo.pop(m.group(2)))}{m.group(5) or ''}{m.group(6)}"
    last = end
    while last > header + 1 and not lines[last - 1].strip():
        last -= 1
    lines[last:last] = [f"{k} = {fmt(v)}\n" for k, v in todo.items()]
    return "".join(lines)
