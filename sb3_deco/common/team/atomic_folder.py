"""Replacing a whole folder atomically: what makes :meth:`DecoTeam.save` crash-safe.

:func:`replace_folder` writes the new contents into a fresh sibling ``.tmp-new-<name>-<token>`` (the same parent,
so the same file system), syncs it, and swaps it in with two renames: the target to ``.tmp-old-<name>-<token>``,
then the new folder to the target; the old one is removed last. Until the first rename the target is the complete
old folder, from the second on the complete new one.

Between the two renames the target is missing, and both siblings with the same token are complete (the old one was
renamed whole; the new one was synced before the first rename). An error or interrupt there renames the old folder
back. A process killed there leaves the pair: :func:`interrupted_swap` finds the new folder, which
:func:`~sb3_deco.common.team.persistence.team_folder` loads (with a warning), and the next save into the target moves it
into place first. Linux's ``renameat2(RENAME_EXCHANGE)`` would swap in one step, but not on every OS or file
system; the two renames work everywhere, with one code path to test.

Any error or interrupt before the swap removes the new folder, and the target stays as it was; an ``OSError`` (a
full disk, also when torch's writer reports it as a ``RuntimeError``) is re-raised on one line naming the target.
A killed save's leftovers are removed by the next save into the same target. A symbolic link is followed: the
folder it names is replaced, and the link kept. One process saves into a folder at a time.
"""

from __future__ import annotations

import os
import re
import secrets
import shutil
from collections.abc import Callable


def fsync_dir(folder: str) -> None:
    """Sync ``folder`` itself: a rename in it is durable once it is (POSIX; Windows cannot open folders)."""
    if os.name != "posix":
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(folder: str) -> None:
    """Sync every file of the flat folder ``folder``, then the folder."""
    for name in os.listdir(folder):
        with open(os.path.join(folder, name), "rb") as f:
            os.fsync(f.fileno())
    fsync_dir(folder)


def _resolved(path: str) -> str:
    # Through symbolic links: a linked folder is replaced where it lies (its file system), and the link kept.
    return os.path.realpath(os.fspath(path))


def _siblings(target: str, kind: str) -> dict[str, str]:
    """:return: token -> path of the ``.tmp-<kind>-<name>-<token>`` siblings of ``target``"""
    parent, name = os.path.split(target)
    pattern = re.compile(re.escape(f".tmp-{kind}-{name}-") + r"([0-9a-f]+)")
    try:
        entries = os.listdir(parent or ".")
    except OSError:
        return {}
    return {m.group(1): os.path.join(parent, n) for n in entries if (m := pattern.fullmatch(n))}


def interrupted_swap(path: str) -> str | None:
    """
    :param path: a folder that :func:`replace_folder` writes
    :return: the complete new folder of a swap killed between its two renames (``path`` missing), else None
    """
    target = _resolved(path)
    if os.path.lexists(target):
        return None
    new, old = _siblings(target, "new"), _siblings(target, "old")
    paired = sorted(new[t] for t in new.keys() & old.keys())
    return paired[-1] if paired else None


def unfinished_saves(path: str) -> list[str]:
    """:return: the new folders that saves into ``path`` left unfinished (a killed save's, before its swap)"""
    return sorted(_siblings(_resolved(path), "new").values())


def _tidy(target: str) -> None:
    # Finish a swap killed between its renames, then remove every leftover: with the target in place, they are
    # the old folders of finished swaps and the unfinished new folders of killed saves.
    new = interrupted_swap(target)
    if new is not None:
        os.rename(new, target)
        fsync_dir(os.path.dirname(target))
    for kind in ("new", "old"):
        for leftover in _siblings(target, kind).values():
            shutil.rmtree(leftover, ignore_errors=True)


def _os_error(exc: BaseException) -> OSError | None:
    # torch's zip writer answers a failed write (a full disk) with a RuntimeError of its own, the OSError behind it.
    seen: BaseException | None = exc
    for _ in range(16):  # a chain is short; the bound guards against a cycle
        if seen is None or isinstance(seen, OSError):
            return seen
        seen = seen.__cause__ or seen.__context__
    return None


def replace_folder(path: str, write: Callable[[str], None]) -> None:
    """
    Replace folder ``path`` (or create it) by what ``write`` puts into an empty folder, atomically (module doc).

    :param path: the folder; its parents are created if needed
    :param write: writes the new contents into the flat folder it is given
    :raises OSError: on one line naming ``path``, if writing or swapping failed (``path`` is then as it was)
    """
    target = _resolved(path)
    parent, name = os.path.split(target)
    os.makedirs(parent, exist_ok=True)
    _tidy(target)
    token = secrets.token_hex(4)
    new = os.path.join(parent, f".tmp-new-{name}-{token}")
    old = os.path.join(parent, f".tmp-old-{name}-{token}")
    swapped = False
    try:
        os.mkdir(new)
        write(new)
        fsync_tree(new)
        if os.path.lexists(target):
            os.rename(target, old)
        os.rename(new, target)
        swapped = True
        fsync_dir(parent)
    except BaseException as exc:
        if not swapped:
            if os.path.lexists(old) and not os.path.lexists(target):
                os.rename(old, target)  # cut between the two renames: the old folder goes back
            shutil.rmtree(new, ignore_errors=True)  # frees the space a full disk needs back
        cause = _os_error(exc)
        if cause is not None and not swapped:
            shown, reason = os.fspath(path), cause.strerror or str(cause)
            raise OSError(cause.errno, f"saving into {shown!r} failed ({reason}); {shown!r} is as it was") from exc
        raise
    shutil.rmtree(old, ignore_errors=True)
