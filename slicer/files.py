"""Input and output files: inputs opened with one-line errors, outputs checked before any work (not
an input, named for what they hold) and written atomically: a temporary file next to the target,
renamed on success.

DESIGN.md, "Errors": no partial output file is ever left.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import stat
import tempfile

from .errors import OutputFailed, UserError


def open_input(path: str | os.PathLike, mode: str = "r", **kw):
    """Open a G-code (or other input) file, a missing or unreadable one being a one-line UserError."""
    try:
        return open(path, mode, **kw)
    except FileNotFoundError:
        raise UserError(f"G-code file not found: {path}; check the path") from None
    except IsADirectoryError:
        raise UserError(f"{path} is a directory, not a G-code file; name the .gcode file") from None
    except PermissionError:
        raise UserError(f"cannot read {path}: permission denied; check its permissions") from None


def not_text_gcode(path: str | os.PathLike, head: bytes) -> str | None:
    """Why a file whose first bytes are ``head`` (64 KiB or so) is not a text G-code file, or None:
    binary G-code (``.bgcode``, which PrusaSlicer writes for Prusa's newer printers and which
    nothing here reads: it would stream to a printer as garbage), or other binary data."""
    if head.startswith(b"GCDE"):
        return (f"{path}: binary G-code (.bgcode), not G-code text: have the slicer write text G-code "
                "(PrusaSlicer: Printer Settings > General > Firmware, untick 'Supports binary G-code')")
    if b"\0" in head:
        return f"{path}: binary data, not G-code text: give a .gcode file"
    return None


HEAD_BYTES = 65536                  # what not_text_gcode is given of a file's start


def regular_input(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a regular file or names none (a pipe, ``/dev/stdin``, a named pipe or a
    device gives its bytes once: a second open of a named pipe waits for another writer for ever)."""
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except OSError:
        return True                     # missing, unreadable: open_input says so


@contextlib.contextmanager
def gcode_input(path: str | os.PathLike):
    """A text G-code input opened once, as a binary file at its start that can be read again (seek to
    0): the file itself, or the bytes of a pipe (``estimate <(...)``, ``cat f.gcode | ... /dev/stdin``,
    a named pipe), which can be read only once, copied into an unnamed temporary file as they are read.
    A missing, unreadable, binary or ``.bgcode`` input is a one-line UserError (:func:`not_text_gcode`,
    on the first 64 KiB, before a pipe of binary data, ``/dev/zero``, is copied)."""
    with open_input(path, "rb") as fh:
        head = fh.read(HEAD_BYTES)
        why = not_text_gcode(path, head)
        if why:
            raise UserError(why)
        if stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
            fh.seek(0)
            yield fh
            return
        try:
            copy = tempfile.TemporaryFile("w+b", prefix=".foamslicer-input-")
        except OSError as exc:
            raise UserError(f"{path}: a pipe, to be read once into a temporary file, but none can be made "
                            f"({exc.strerror or exc}); give the G-code as a file, or set TMPDIR to a folder "
                            "that can be written in") from None
        with copy:
            try:
                copy.write(head)
                shutil.copyfileobj(fh, copy)
                copy.seek(0)
            except OSError as exc:
                kind = OutputFailed if exc.errno in _FULL else UserError
                raise kind(f"{path}: a pipe, read once into a temporary file: {exc.strerror or exc} there; "
                           "free some space, give the G-code as a file, or set TMPDIR") from None
            yield copy


# A command's arguments that name files it reads, and what to call them in an error.
INPUT_ARGS = (("model", "model"), ("gcode", "G-code file"), ("fields", "fields file"),
              ("printer", "printer profile"), ("material", "material profile"))


def refuse_overwriting_inputs(args) -> None:
    """A one-line UserError when a command's output (``args.out``) is one of the files it reads: those
    its arguments name (INPUT_ARGS) and those that its fields read (an image field's PNG, a voxels
    field's NPY, of ``--fields`` and ``--field``).

    DESIGN.md, "Errors": nothing is lost.  ``foamslicer slice part.stl -o part.stl`` would
    otherwise replace the model with its G-code, and ``preview part.gcode --out part.gcode`` the
    G-code with a picture.  Checked before any work; ``args.in_place`` names the inputs a command
    may write over by design (``postprocess`` edits its G-code in place).
    """
    out = getattr(args, "out", None)
    if not out or not os.path.isfile(out):
        return
    inputs = []
    for name, what in INPUT_ARGS:
        ref = getattr(args, name, None)
        if name in getattr(args, "in_place", ()) or not isinstance(ref, str | os.PathLike):
            continue
        inputs.append((ref, what))
    inputs += _field_files(args)
    for ref, what in inputs:
        if os.path.isfile(ref) and os.path.samefile(ref, out):
            raise UserError(f"{out} is the {what} this command reads: writing the output there would replace "
                            "it; choose another output path")


def _field_files(args) -> list:
    """The files that the fields of ``--fields`` and ``--field`` read (images, voxels), as (path, what)
    (``slicer.fields.referenced_files``); none for a command without those options."""
    fields_file = getattr(args, "fields", None)
    field_args = getattr(args, "field", None) or ()
    if not isinstance(fields_file, str | os.PathLike):
        fields_file = None
    if fields_file is None and not field_args:
        return []
    from .fields import referenced_files

    return referenced_files(fields_file, [t for t in field_args if isinstance(t, str)])


def output_named(path: str, suffixes: tuple[str, ...], what: str, option: str = "--out") -> None:
    """Refuse, before any work, an output whose name ends in none of ``suffixes`` (any case): a
    picture named .jpg would hold PNG data; a device or pipe (``/dev/stdout``, ``/dev/null``) is
    written as it is, whatever its name.  ``what`` says what the file holds, ``option`` the
    command's option that named it.  A name too long is refused too (:func:`name_fits`)."""
    stem, ext = os.path.splitext(str(path))
    name_fits(path)
    if ext.lower() not in suffixes and not _stream(_followed(path)):      # (/dev/stdout, a pipe: as it is)
        raise UserError(f"{option} {path}: {what}; name it {' or '.join(suffixes)} (e.g. {stem}{suffixes[0]})")


def name_fits(path: str | os.PathLike, kind: str = "output") -> None:
    """A one-line UserError, before any work, where a part of ``path`` is longer than a file name may be
    (NAME_MAX: 255 bytes on most file systems), or the whole of it longer than a path (PATH_MAX): its
    file would otherwise fail to open (ENAMETOOLONG) only once all the work is done. ``kind`` names
    the path in the fix ("choose a shorter output name")."""
    path = os.fspath(path)
    whole = os.fsencode(os.path.abspath(path))
    at = os.path.dirname(whole)
    while not os.path.isdir(at) and at != os.path.dirname(at):
        at = os.path.dirname(at)                 # the nearest folder there is: its file system's limits
    name_max, path_max = 255, 4096
    with contextlib.suppress(OSError, ValueError):
        name_max, path_max = os.pathconf(at, "PC_NAME_MAX"), os.pathconf(at, "PC_PATH_MAX")
    for part in os.fsencode(path).split(b"/"):
        if len(part) > name_max:
            shown = os.fsdecode(part)
            shown = shown if len(shown) <= 40 else f"{shown[:20]}...{shown[-12:]}"
            raise UserError(f"{shown}: a name of {len(part)} bytes, more than the {name_max} a file or folder "
                            f"name may have (NAME_MAX); choose a shorter {kind} name")
    if len(whole) >= path_max:
        raise UserError(f"{path[:40]}...: a path of {len(whole)} bytes, more than the {path_max - 1} a path may "
                        f"have (PATH_MAX); choose a shorter {kind} path")


def name_too_long(exc: OSError) -> UserError | None:
    """The one line for an ``OSError`` ENAMETOOLONG that names its file, None for any other error.

    Outputs are checked before any work (:func:`name_fits`), but an input (a model, G-code, a
    test-machine export, ``--db``, ``--printer``...) reaches ``stat``/``open`` in a place of its own
    in each command; a name no file can have is the user's mistake in all of them alike, so the CLI
    maps it here, once, at the top (``slicer.cli.main``), rather than at every such place."""
    if exc.errno != errno.ENAMETOOLONG or exc.filename is None:
        return None
    path = os.fsdecode(exc.filename)
    try:
        name_fits(path, kind="file")
    except UserError as err:
        return err
    return UserError(f"{path[:40]}...: {exc.strerror} (ENAMETOOLONG); choose a shorter file name")


def output_folder(path: str | os.PathLike) -> str:
    """The folder an output file goes in; a UserError where it does not exist, where ``path`` is a
    folder itself (the rename at the end would fail on it, after all the work), where it is ``-``,
    which would be a file named ``-`` in the current folder to one who meant standard output, or
    where its name is too long (:func:`name_fits`)."""
    path = os.fspath(path)
    if path == "-":
        raise UserError("-o -: standard output is not supported; give a file name")
    name_fits(path)
    if os.path.isdir(path):
        raise UserError(f"{path} is a folder: give the output a file name (in that folder or elsewhere)")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise UserError(f"{path}: folder {folder} does not exist (create it or choose another output path)")
    return folder


# Errors of writing that say the disk, not the program, is at fault.
_FULL = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


def _unwritable(path: str, folder: str, exc: OSError) -> UserError:
    return UserError(f"{path}: cannot write in {folder} ({exc.strerror or exc}); choose another output path")


@contextlib.contextmanager
def _disk_full_is_one_line(path: str):
    try:
        yield
    except OSError as exc:
        if exc.errno not in _FULL:
            raise
        raise OutputFailed(f"{path}: {exc.strerror} while writing; nothing was written (free some space, "
                           "or choose another output path)") from None


def _stream(path: str) -> bool:
    """Whether ``path`` is an existing file that is not a regular one (``/dev/stdout``, ``/dev/null``,
    a named pipe): written as it is, no temporary file beside it and no rename over it (which would
    put a regular file in the device's place)."""
    try:
        return os.path.exists(path) and not os.path.isfile(path) and not os.path.isdir(path)
    except OSError:
        return False


def _followed(path: str | os.PathLike) -> str:
    """``path``, a symbolic link to a file followed to it (the file is replaced, the link kept); one
    to a device or pipe kept as it is (``/dev/stdout`` links to ``/proc/self/fd/1``, and that, where
    standard output is a pipe, to ``pipe:[...]``, which is no path to open)."""
    path = os.fspath(path)
    if os.path.islink(path) and not _stream(path):
        path = os.path.realpath(path)
    return path


def replacement_mode(path: str) -> int:
    """The permissions a file written over ``path`` gets: those of the file there now (a file edited in
    place stays as private, or as executable, as it was), else what ``open`` gives a new file (0o666
    less the umask)."""
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, mode: str = "w", **kw):
    """Open a temporary sibling of ``path`` for writing; rename over ``path`` only if the block succeeds.
    A folder that cannot be written in, or a disk that fills up, is a one-line error. A symbolic link
    is followed (its target replaced, the link kept); a device or pipe is written directly. The new
    file keeps the permissions of the one it replaces (:func:`replacement_mode`)."""
    path = _followed(path)
    folder = output_folder(path)
    if _stream(path):
        try:
            fh = open(path, mode, **kw)
        except OSError as exc:
            raise _unwritable(path, folder, exc) from None
        with _disk_full_is_one_line(path), fh:
            yield fh
        return
    try:
        fd, tmp = tempfile.mkstemp(prefix=".foamslicer-", suffix=".part", dir=folder)
    except OSError as exc:
        raise _unwritable(path, folder, exc) from None
    try:
        with _disk_full_is_one_line(path):
            with os.fdopen(fd, mode, **kw) as fh:
                yield fh
            os.chmod(tmp, replacement_mode(path))
            os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def temporary_beside(path: str | os.PathLike, mode: str = "w+", **kw):
    """An unnamed temporary file in the folder ``path`` goes in, for a body written before the header
    that goes above it (``atomic_output`` then writes both); gone when the block ends. The same
    one-line errors as ``atomic_output``."""
    path = _followed(path)
    folder = output_folder(path)
    if _stream(path):
        folder = tempfile.gettempdir()            # not /dev: the body waits in the system's temporary folder
    try:
        fh = tempfile.TemporaryFile(mode, dir=folder, prefix=".foamslicer-body-", **kw)
    except OSError as exc:
        raise _unwritable(path, folder, exc) from None
    with _disk_full_is_one_line(path), fh:          # (closing flushes: it may find the disk full too)
        yield fh
