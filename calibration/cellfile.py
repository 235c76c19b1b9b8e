"""Write a calibrated T_world_temp back into a cell file, touching nothing else.

The edit is textual: only the top-level ``T_world_temp:`` block (and a
``T_world_temp_sigma:`` block if present) is replaced, so comments and formatting elsewhere
survive. The new text is checked by loading it with :func:`sewtwin.cell.load_cell` before the
original is replaced (atomically, :func:`sewtwin.fileio.atomic_write`), and the original is
kept as ``CELL.yaml.bak`` (``CELL.yaml.bak.1``, ``.2`` ... on later writes, so the first
backup survives). Symlinks are followed, the permission bits kept, read-only cells refused.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import stat
from pathlib import Path

import numpy as np

from sewtwin.errors import CalibrationError, ConfigError
from sewtwin.fileio import atomic_write
from sewtwin.transforms import pose_from_transform

__all__ = ["replace_T_world_temp_text", "write_T_world_temp"]

_TOP = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\s*:")


def _block(lines, key) -> tuple[int, int] | None:
    """[start, end) line range of the top-level block ``key:`` (its indented lines too)."""
    start = None
    for i, ln in enumerate(lines):
        m = _TOP.match(ln)
        if start is None:
            if m and m.group(1) == key:
                start = i
        elif m or (ln.strip() and not ln[0].isspace() and not ln.lstrip().startswith("#")):
            end = i
            # Trailing blank or comment lines at column 0 belong to what follows.
            while end > start + 1 and (not lines[end - 1].strip()
                                       or lines[end - 1].startswith("#")):
                end -= 1
            return start, end
    if start is None:
        return None
    end = len(lines)
    while end > start + 1 and (not lines[end - 1].strip() or lines[end - 1].startswith("#")):
        end -= 1
    return start, end


def replace_T_world_temp_text(text: str, T_world_temp, sigma_position_mm, sigma_rotation_deg,
                              note: str = "") -> str:
    """The cell text with new ``T_world_temp`` and ``T_world_temp_sigma`` blocks.

    Parameters
    ----------
    text : str
        Cell YAML.
    T_world_temp : (4, 4) array_like
    sigma_position_mm, sigma_rotation_deg : (3,) array_like
        1-sigma along / about world x, y, z.
    note : str
        Comment put on the ``T_world_temp:`` line.

    Raises
    ------
    sewtwin.errors.ConfigError
        No top-level ``T_world_temp:`` block in the text.
    """
    lines = text.splitlines(keepends=True)
    old = _block(lines, "T_world_temp_sigma")
    if old is not None:          # replaced below, next to T_world_temp
        lines = lines[:old[0]] + lines[old[1]:]
    blk = _block(lines, "T_world_temp")
    if blk is None:
        raise ConfigError("no top-level T_world_temp block to replace", field="T_world_temp")
    p, q = pose_from_transform(np.asarray(T_world_temp, float))
    sp = [float(v) for v in np.ravel(sigma_position_mm)]
    sr = [float(v) for v in np.ravel(sigma_rotation_deg)]
    nl = "\r\n" if lines[blk[0]].endswith("\r\n") else "\n"
    comment = "# paper eq. 15 (T_world2temp)" + (f"; {note}" if note else "")
    new = [f"{'T_world_temp:':<38}{comment}{nl}",
           f"  position_m: [{p[0]:.7f}, {p[1]:.7f}, {p[2]:.7f}]{nl}",
           f"  quaternion_xyzw: [{q[0]:.9f}, {q[1]:.9f}, {q[2]:.9f}, {q[3]:.9f}]{nl}",
           f"{'T_world_temp_sigma:':<38}# 1-sigma along/about world x, y, z{nl}",
           f"  position_mm: [{sp[0]:.4f}, {sp[1]:.4f}, {sp[2]:.4f}]{nl}",
           f"  rotation_deg: [{sr[0]:.5f}, {sr[1]:.5f}, {sr[2]:.5f}]{nl}"]
    return "".join(lines[:blk[0]] + new + lines[blk[1]:])


def _backup_name(path: Path) -> Path:
    """``CELL.yaml.bak`` if free, else the first free ``CELL.yaml.bak.N`` (N = 1, 2, ...):
    the first backup (the file before any calibration) is never overwritten."""
    bak = path.with_name(path.name + ".bak")
    n = 0
    while bak.exists() or bak.is_symlink():
        n += 1
        bak = path.with_name(f"{path.name}.bak.{n}")
    return bak


def write_T_world_temp(cell_path, T_world_temp, sigma_position_mm, sigma_rotation_deg,
                       note: str = "") -> Path:
    """Replace T_world_temp in a cell file (numbered backup, verified, atomic).

    A symbolic link is followed: the file it names is edited (and backed up beside it), the
    link stays. The file keeps its permission bits. A read-only file (no write bit) is
    refused. The backup is ``CELL.yaml.bak``, or ``CELL.yaml.bak.N`` when earlier backups
    exist, so the original is never lost.

    Returns
    -------
    Path
        The backup file.

    Raises
    ------
    sewtwin.errors.ConfigError
        The file cannot be read, is read-only, has no T_world_temp block, the edited file does
        not load back with the new pose, or the disk refuses the write (no space, no
        permission): then nothing is written and no backup is left.
    """
    from sewtwin.cell import load_cell

    link = Path(cell_path)
    path = Path(os.path.realpath(link))
    try:
        text = path.read_text()
        st = path.stat()
    except OSError as e:
        raise ConfigError(f"cannot read cell file: {e.strerror}", file=link) from None
    mode = stat.S_IMODE(st.st_mode)
    if not mode & 0o222 or not os.access(path, os.W_OK):
        raise ConfigError("cell file is read-only; not written (make it writable, or write "
                          "the result with --out)", file=link)
    try:
        new = replace_T_world_temp_text(text, T_world_temp, sigma_position_mm,
                                        sigma_rotation_deg, note)
    except ConfigError as e:
        raise ConfigError(e.message, file=link, field=e.field) from None
    cell = _load_edited(path, new, link, load_cell)
    if not np.allclose(cell.T_world_temp, T_world_temp, atol=1e-6):
        raise CalibrationError("the edited cell file loads with a different T_world_temp; "
                               "nothing was written", file=link)
    bak = _backup_name(path)
    try:
        shutil.copy2(path, bak)
        with atomic_write(path, newline="") as f:
            f.write(new)
        os.chmod(path, mode)
    except BaseException as e:
        with contextlib.suppress(OSError):
            if bak.exists() and path.read_text() == text:
                os.unlink(bak)   # the cell is unchanged: the backup is not needed
        if isinstance(e, OSError):
            raise ConfigError(f"cannot write cell file: {e.strerror or e}; nothing was "
                              f"written", file=link) from None
        raise
    return bak


def _load_edited(path: Path, new: str, link: Path, load_cell):
    """Load the edited text from a temporary file beside the cell (relative paths resolve
    as for the cell itself); the temporary file is always removed."""
    import tempfile

    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.calibcheck.", suffix=path.suffix,
                                   dir=path.parent)
    except OSError as e:
        raise ConfigError(f"cannot write beside the cell file: {e.strerror or e}; nothing was "
                          f"written", file=link) from None
    try:
        try:
            with os.fdopen(fd, "w", newline="") as f:
                f.write(new)
        except OSError as e:
            raise ConfigError(f"cannot write beside the cell file: {e.strerror or e}; nothing "
                              f"was written", file=link) from None
        try:
            return load_cell(tmp)
        except ConfigError as e:
            raise ConfigError(f"the edited cell file would not load ({e.message}); nothing "
                              f"was written", file=link) from None
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
