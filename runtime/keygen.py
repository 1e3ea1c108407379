"""``swarm-keygen FILE``: make a new swarm key (32 random bytes, mode 600), never over an old one.

Every command of a swarm takes the key as ``--signing-key FILE`` (MAVLink 2 signing, CAN
authentication, model signatures; docs/protocol.md section 9.4).  The file appears whole or not
at all: the bytes go to a private temporary file beside it, which is then hard-linked to the
name (the link fails if the name exists, so a key in use is never replaced, not even by a race).
"""

from __future__ import annotations

import errno
import os
import secrets
from pathlib import Path

from runtime.cli_args import SIGNING_KEY_OPTION, command, command_parser, setup_logging
from runtime.errors import ConfigError

__all__ = ["KEY_BYTES", "write_new_key", "main"]

#: a swarm key's length: HMAC-SHA-256's key for MAVLink 2 signing (what runtime.keys reads)
KEY_BYTES = 32
#: owner read/write only: runtime.keys refuses a key other users may read
KEY_FILE_MODE = 0o600


def write_new_key(path: Path) -> None:
    """Write ``KEY_BYTES`` bytes from :mod:`secrets` to ``path`` (mode 600); ConfigError if it exists."""
    path = Path(path)
    if path.exists() or path.is_symlink():
        raise ConfigError(f"{path} exists; refusing to overwrite a swarm key (remove it first or name another file)")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise ConfigError(f"{path}: folder {folder} does not exist")
    temporary = folder / f".{path.name}.{secrets.token_hex(8)}.tmp"
    try:
        fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, KEY_FILE_MODE)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot write in {folder}: {exc.strerror}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), KEY_FILE_MODE)  # whatever the umask said
            f.write(secrets.token_bytes(KEY_BYTES))
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(temporary, path)
        except FileExistsError:
            raise ConfigError(f"{path} exists; refusing to overwrite a swarm key (remove it first or name another file)") from None
        except OSError as exc:
            if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.EXDEV):
                raise ConfigError(f"{path}: {exc.strerror}") from None
            # a file system without hard links: an exclusive create of the name itself, then the bytes
            _write_exclusive(path, temporary.read_bytes())
    finally:
        temporary.unlink(missing_ok=True)


def _write_exclusive(path: Path, data: bytes) -> None:
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, KEY_FILE_MODE)
    except FileExistsError:
        raise ConfigError(f"{path} exists; refusing to overwrite a swarm key (remove it first or name another file)") from None
    with os.fdopen(fd, "wb") as f:
        os.fchmod(f.fileno(), KEY_FILE_MODE)
        f.write(data)


@command("swarm-keygen")
def main(argv: list[str] | None = None) -> int:
    parser = command_parser(
        "swarm-keygen",
        f"Make a new swarm key: {KEY_BYTES} random bytes in FILE, readable by you only (mode 600). "
        f"Give it to every command of the swarm as {SIGNING_KEY_OPTION} FILE; copy it to each robot "
        "over a channel you trust, and keep it out of git.",
    )
    parser.add_argument("file", type=Path, metavar="FILE", help="where the key goes (refused if it exists)")
    args = parser.parse_args(argv)
    setup_logging(args)
    write_new_key(args.file)
    if not args.quiet:
        print(f"wrote {args.file} ({KEY_BYTES} random bytes, mode 600): {SIGNING_KEY_OPTION} {args.file}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
