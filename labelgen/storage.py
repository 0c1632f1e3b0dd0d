"""Where files live: a local path or an object-store URI (``s3://bucket/prefix/...``).

Public: :func:`is_uri`, :func:`location`, :func:`join`, :func:`relative`, :func:`name_of`,
:func:`parent_of`, :func:`read_bytes`, :func:`open_input`, :func:`arrow_filesystem`, :func:`stat`, :func:`exists`,
:func:`is_dir`, :func:`list_names`, :func:`delete`, :func:`upload`, :func:`put_bytes`,
:func:`create_if_absent`, :func:`missing_reason`, :func:`remote_fs`, :func:`cache_dir`, :func:`mirror`,
:class:`Stat`, :class:`ConditionalWriteUnsupported`.

A *location* is either a :class:`pathlib.Path` (local: every function here is a thin wrapper of
``os``/``pathlib``, and local builds keep their write path unchanged) or a URI string
``scheme://bucket/key`` handled by fsspec (``s3fs`` for ``s3://``, imported lazily: without it a
:class:`~labelgen.errors.MissingExtraError` names ``pip install 'labelgen[remote]'``). Remote stores
are configured the usual way: ``AWS_ACCESS_KEY_ID``/``AWS_SECRET_ACCESS_KEY``/``AWS_PROFILE``,
``~/.aws/config``, and ``AWS_ENDPOINT_URL`` for S3-compatible stores (MinIO, Ceph, R2, moto).

An object store has no rename, but an object becomes visible only complete (one PUT, or the
completion of a multipart upload), so a writer builds the file locally and uploads it once: the
writers in :mod:`labelgen.manifests.shards` do that. :func:`create_if_absent` is an exclusive
create (``O_CREAT|O_EXCL`` locally, a conditional PUT ``If-None-Match: *`` on S3).

Errors of a remote store: a missing object is a ``FileNotFoundError`` naming the URI (or the
``None``/``False``/``[]`` the function documents); anything else the store raises (an endpoint
that does not answer, refused credentials, a denied request: botocore's and aiohttp's exceptions,
which are not all ``OSError``) becomes one :class:`~labelgen.errors.StorageError` naming the URI,
what was being done and what to check, which the command line prints as one line.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from labelgen.errors import LabelgenError, StorageError

__all__ = [
    "Stat",
    "ConditionalWriteUnsupported",
    "is_uri",
    "location",
    "join",
    "relative",
    "name_of",
    "parent_of",
    "read_bytes",
    "open_input",
    "arrow_filesystem",
    "stat",
    "exists",
    "is_dir",
    "list_names",
    "delete",
    "upload",
    "put_bytes",
    "create_if_absent",
    "missing_reason",
    "remote_fs",
    "cache_dir",
    "mirror",
    "file_sha256",
    "Location",
]

Location = Path | str
_URI = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


class ConditionalWriteUnsupported(StorageError):
    """The object store refused a conditional write (``If-None-Match``): exclusive creates, and so
    scene claims of several jobs writing into one prefix, are not possible there."""


def is_uri(value: Any) -> bool:
    """Whether ``value`` is an object-store URI (``scheme://...``; ``file://`` is local)."""
    return isinstance(value, str) and bool(_URI.match(value)) and not value.startswith("file://")


def location(value: str | os.PathLike[str]) -> Location:
    """A URI string (no trailing ``/``) for a URI, else a :class:`Path`."""
    if is_uri(value):
        return str(value).rstrip("/")
    s = os.fspath(value)
    if isinstance(s, str) and s.startswith("file://"):
        s = s[len("file://") :]
    return Path(s)


def join(base: Location, *parts: str) -> Location:
    """``base / part / ...`` for a path or a URI (parts are ``/``-separated relative keys)."""
    if isinstance(base, Path):
        return base.joinpath(*parts)
    keys = [p.strip("/") for p in parts if p and p.strip("/")]
    return "/".join([str(base).rstrip("/"), *keys])


def relative(loc: Location, base: Location) -> str:
    """The ``/``-separated key of ``loc`` below ``base``."""
    if isinstance(loc, Path) and isinstance(base, Path):
        return loc.relative_to(base).as_posix()
    loc_s, base_s = str(loc), str(base).rstrip("/") + "/"
    if not loc_s.startswith(base_s):
        raise ValueError(f"{loc} is not below {base}")
    return loc_s[len(base_s) :]


def name_of(loc: Location) -> str:
    return loc.name if isinstance(loc, Path) else str(loc).rstrip("/").rsplit("/", 1)[-1]


def parent_of(loc: Location) -> Location:
    return loc.parent if isinstance(loc, Path) else str(loc).rstrip("/").rsplit("/", 1)[0]


# --- remote file systems ---------------------------------------------------------------------


def remote_fs(uri: str) -> tuple[Any, str]:
    """``(fsspec filesystem, path inside it)`` of a URI; the filesystem instance is cached by fsspec."""
    try:
        import fsspec
    except ImportError:
        raise _missing(uri) from None
    # No listing cache: other jobs (and the resume checks) change the store behind this process.
    options: dict[str, Any] = {}
    if uri.split("://", 1)[0] in ("s3", "s3a"):
        options["use_listings_cache"] = False
        # fsspec caches one filesystem per set of arguments: name the endpoint, so that a process whose
        # AWS_ENDPOINT_URL changes (a test server, a second store) does not reuse a client of the old one.
        if os.environ.get("AWS_ENDPOINT_URL"):
            options["endpoint_url"] = os.environ["AWS_ENDPOINT_URL"]
    try:
        fs, path = fsspec.core.url_to_fs(uri, **options)
    except ImportError:
        raise _missing(uri) from None
    except ValueError as exc:
        raise StorageError(f"{uri}: not a storage URI fsspec knows ({exc}); use s3://bucket/prefix") from None
    return fs, path


def _missing(uri: str) -> LabelgenError:
    from labelgen.errors import MissingExtraError

    return MissingExtraError(
        f"{uri}: object storage needs fsspec and s3fs; install them with pip install 'labelgen[remote]'"
    )


# Top-level packages whose exceptions are the store's (botocore's EndpointConnectionError,
# NoCredentialsError and ClientError are not OSError); matched by module name, so that botocore
# is never imported here.
_STORE_PACKAGES = frozenset(
    {"botocore", "aiobotocore", "boto3", "aiohttp", "s3fs", "fsspec", "urllib3", "requests", "gcsfs", "adlfs", "azure"}
)
_CONNECT_ERRORS = ("EndpointConnectionError", "ConnectionError", "ClientConnectorError", "ConnectTimeoutError")
_CREDENTIAL_ERRORS = ("NoCredentialsError", "PartialCredentialsError", "CredentialRetrievalError")


def _is_store_error(exc: BaseException) -> bool:
    return any(cls.__module__.split(".", 1)[0] in _STORE_PACKAGES for cls in type(exc).__mro__)


def _remote_error(exc: BaseException, uri: str, doing: str) -> StorageError:
    """One line: the URI, what was being done, the store's error (first line) and what to check."""
    name = type(exc).__name__
    text = " ".join(str(exc).split()) or name
    if len(text) > 300:
        text = text[:297] + "..."
    names = {cls.__name__ for cls in type(exc).__mro__}
    endpoint = os.environ.get("AWS_ENDPOINT_URL") or os.environ.get("AWS_ENDPOINT_URL_S3")
    if names & set(_CONNECT_ERRORS) or isinstance(exc, (ConnectionError, TimeoutError)):
        where = f"AWS_ENDPOINT_URL={endpoint}" if endpoint else "the store (no AWS_ENDPOINT_URL is set: AWS S3)"
        hint = f"could not reach the store; check that {where} is right and the store is running and reachable"
    elif names & set(_CREDENTIAL_ERRORS):
        hint = "no usable credentials; set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, or AWS_PROFILE"
    elif isinstance(exc, FileNotFoundError):  # a write into a bucket that does not exist
        hint = "check the bucket name and AWS_ENDPOINT_URL, or create the bucket"
    elif isinstance(exc, PermissionError):
        hint = "access denied; check the credentials (AWS_ACCESS_KEY_ID / AWS_PROFILE) and the bucket's permissions"
    else:
        hint = (
            "check the bucket name, the credentials (AWS_ACCESS_KEY_ID / AWS_PROFILE) and, for an S3-compatible "
            "store, AWS_ENDPOINT_URL"
        )
    return StorageError(f"{uri}: {doing} failed ({name}: {text}); {hint}", path=uri)


def _translated(exc: BaseException, uri: str, doing: str) -> BaseException:
    """What to raise for ``exc``, raised by the store while ``doing``: a :class:`StorageError` for
    an ``OSError`` or an exception of the store's packages (botocore's are not ``OSError``);
    labelgen's own errors and anything else (a bug) as they are."""
    if isinstance(exc, LabelgenError) or not (isinstance(exc, OSError) or _is_store_error(exc)):
        return exc
    return _remote_error(exc, uri, doing)


@dataclass(frozen=True)
class Stat:
    """What a store says about a file: size, modification time (ns) and, on object stores, the ETag."""

    size: int
    mtime_ns: int | None
    etag: str | None = None


def _remote_stat(info: dict[str, Any]) -> Stat:
    mtime = info.get("LastModified") or info.get("mtime")
    ns = None
    if mtime is not None:
        ns = int(mtime.timestamp() * 1e9) if hasattr(mtime, "timestamp") else int(float(mtime) * 1e9)
    etag = info.get("ETag") or info.get("etag")
    return Stat(size=int(info.get("size") or 0), mtime_ns=ns, etag=str(etag).strip('"') if etag else None)


# --- reading ---------------------------------------------------------------------------------


def read_bytes(loc: Location) -> bytes:
    """The whole file; ``FileNotFoundError`` when it does not exist."""
    if isinstance(loc, Path):
        return loc.read_bytes()
    fs, path = remote_fs(loc)
    try:
        return fs.cat_file(path)
    except FileNotFoundError:
        raise FileNotFoundError(loc) from None
    except Exception as exc:
        raise _translated(exc, loc, "reading") from None


def open_input(loc: Location, sequential: bool = False) -> IO[bytes]:
    """A seekable binary file for reading. On an object store every read is one ranged GET of just
    the bytes asked for (pyarrow reads a Parquet footer, then only the column chunks it needs), or,
    with ``sequential`` (reading a whole file, e.g. to hash it), 8 MiB blocks read ahead."""
    if isinstance(loc, Path):
        return open(loc, "rb")  # noqa: SIM115 - the caller closes it
    fs, path = remote_fs(loc)
    try:
        if sequential:
            return _RemoteFile(fs.open(path, "rb", block_size=8 << 20, cache_type="readahead"), loc)
        return _RemoteFile(fs.open(path, "rb", cache_type="none"), loc)
    except FileNotFoundError:
        raise FileNotFoundError(loc) from None
    except Exception as exc:
        raise _translated(exc, loc, "opening") from None


def file_sha256(path: Location | str, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes (a local file or an object), streamed in 1 MiB chunks: the one
    hasher of shards, model weights and dataset index files."""
    h = hashlib.sha256()
    with open_input(location(path), sequential=True) as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


class _RemoteFile:
    """An open remote file (fsspec's) whose reads and seeks raise a :class:`StorageError` for what
    the store raises (an endpoint gone mid-read); everything else is the file's own."""

    def __init__(self, fh: Any, uri: str) -> None:
        self._fh = fh
        self._uri = uri

    def __getattr__(self, name: str) -> Any:
        return getattr(self._fh, name)

    def __enter__(self) -> _RemoteFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self._fh.close()

    def __iter__(self) -> Iterator[bytes]:
        return iter(self._fh)

    def _call(self, method: str, *args: Any) -> Any:
        try:
            return getattr(self._fh, method)(*args)
        except FileNotFoundError:
            raise FileNotFoundError(self._uri) from None
        except Exception as exc:
            raise _translated(exc, self._uri, "reading") from None

    def read(self, *args: Any) -> bytes:
        return self._call("read", *args)

    def readinto(self, *args: Any) -> int:
        return self._call("readinto", *args)

    def readline(self, *args: Any) -> bytes:
        return self._call("readline", *args)

    def seek(self, *args: Any) -> int:
        return self._call("seek", *args)


def arrow_filesystem(loc: Location) -> tuple[Any, str]:
    """``(pyarrow filesystem, path in it)`` for ``pyarrow.dataset`` and friends: the local file
    system, or the fsspec filesystem wrapped for Arrow (``PyFileSystem(FSSpecHandler(fs))``)."""
    import pyarrow.fs as pafs

    if isinstance(loc, Path):
        return pafs.LocalFileSystem(), str(loc)
    fs, path = remote_fs(loc)
    return pafs.PyFileSystem(pafs.FSSpecHandler(fs)), path


def stat(loc: Location) -> Stat | None:
    """Size, mtime and ETag of a file; ``None`` when there is no such file."""
    if isinstance(loc, Path):
        try:
            st = os.stat(loc)
        except (FileNotFoundError, NotADirectoryError):
            return None
        return Stat(size=st.st_size, mtime_ns=st.st_mtime_ns)
    fs, path = remote_fs(loc)
    try:
        info = fs.info(path, refresh=True) if _takes_refresh(fs) else fs.info(path)
    except FileNotFoundError:
        return None
    except Exception as exc:
        raise _translated(exc, loc, "reading the size and ETag") from None
    if info.get("type") == "directory":
        return None
    return _remote_stat(info)


def _takes_refresh(fs: Any) -> bool:
    return type(fs).__name__ == "S3FileSystem"


def exists(loc: Location) -> bool:
    return stat(loc) is not None


def is_dir(loc: Location) -> bool:
    """A local folder, or a prefix with at least one object below it."""
    if isinstance(loc, Path):
        return loc.is_dir()
    fs, path = remote_fs(loc)
    try:
        return bool(fs.ls(path, detail=False, refresh=True) if _takes_refresh(fs) else fs.ls(path, detail=False))
    except FileNotFoundError:
        return False
    except Exception as exc:
        raise _translated(exc, loc, "listing") from None


def missing_reason(loc: Location) -> str | None:
    """Why the folder (or prefix) ``loc`` holds nothing, in words for an error message: on an
    object store ``"bucket 'b' does not exist ..."`` or ``"no objects below s3://b/p (no such
    prefix in bucket 'b')"``, locally ``"no such folder"``; ``None`` when it exists. Only for
    error paths: on a store it costs a request or two."""
    if isinstance(loc, Path):
        return None if loc.is_dir() else "no such folder"
    if is_dir(loc):
        return None
    fs, path = remote_fs(loc)
    bucket = path.strip("/").split("/", 1)[0]
    try:
        fs.info(bucket)
    except FileNotFoundError:
        return f"bucket {bucket!r} does not exist (check the bucket name and AWS_ENDPOINT_URL, or create the bucket)"
    except Exception as exc:
        raise _translated(exc, loc, "looking up the bucket") from None
    return f"no objects below {loc} (no such prefix in bucket {bucket!r})"


def list_names(folder: Location, suffix: str = "", hidden: bool = False) -> list[str]:
    """Sorted names of the files directly in ``folder`` ending in ``suffix`` (dot files only with
    ``hidden``); ``[]`` when the folder does not exist."""
    if isinstance(folder, Path):
        try:
            names = [e.name for e in os.scandir(folder) if e.is_file()]
        except (FileNotFoundError, NotADirectoryError):
            return []
    else:
        fs, path = remote_fs(folder)
        try:
            kw = {"refresh": True} if _takes_refresh(fs) else {}
            entries = fs.ls(path, detail=True, **kw)
        except FileNotFoundError:
            return []
        except Exception as exc:
            raise _translated(exc, folder, "listing") from None
        names = [e["name"].rstrip("/").rsplit("/", 1)[-1] for e in entries if e.get("type") != "directory"]
    return sorted(n for n in names if n.endswith(suffix) and (hidden or not n.startswith(".")))


# --- writing (remote; local writes stay in labelgen.manifests.shards) -------------------------


def delete(loc: Location) -> None:
    """Remove a file; nothing when it does not exist."""
    if isinstance(loc, Path):
        loc.unlink(missing_ok=True)
        return
    fs, path = remote_fs(loc)
    try:
        fs.rm_file(path)
    except FileNotFoundError:
        pass
    except Exception as exc:
        raise _translated(exc, loc, "deleting") from None


def upload(local: Path, uri: str) -> Stat:
    """Upload a complete local file as one object (it becomes visible only complete); returns the
    object's stat (size, mtime, ETag) as the store reports it after the upload."""
    fs, path = remote_fs(uri)
    try:
        fs.put_file(str(local), path)
    except Exception as exc:
        raise _translated(exc, uri, "uploading") from None
    st = stat(uri)
    if st is None or st.size != os.path.getsize(local):
        raise StorageError(f"{uri}: the upload did not leave an object of {os.path.getsize(local)} bytes; re-run")
    return st


def put_bytes(uri: str, data: bytes) -> Stat:
    """Write ``data`` as one object (one PUT: visible only complete)."""
    fs, path = remote_fs(uri)
    try:
        fs.pipe_file(path, data)
    except Exception as exc:
        raise _translated(exc, uri, "writing") from None
    st = stat(uri)
    if st is None or st.size != len(data):
        raise StorageError(f"{uri}: the write did not leave an object of {len(data)} bytes; re-run")
    return st


def create_if_absent(loc: Location, data: bytes) -> bool:
    """Create ``loc`` holding ``data`` only if it does not exist; ``False`` if it already does.
    Of two writers racing, exactly one gets ``True``. On an object store this is a conditional PUT
    (``If-None-Match: *``); a store that does not support it raises :class:`ConditionalWriteUnsupported`."""
    if isinstance(loc, Path):
        loc.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(loc, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        return True
    fs, path = remote_fs(loc)
    try:
        fs.pipe_file(path, data, mode="create")
    except FileExistsError:
        return False
    except (TypeError, NotImplementedError) as exc:  # a filesystem without mode="create"
        raise _unsupported(loc, exc) from None
    except Exception as exc:
        if "NotImplemented" in str(exc) or "not implemented" in str(exc).lower():
            raise _unsupported(loc, exc) from None
        raise _translated(exc, loc, "exclusive create") from None
    return True


def _unsupported(loc: str, exc: BaseException) -> ConditionalWriteUnsupported:
    return ConditionalWriteUnsupported(
        f"{loc}: this object store does not support conditional writes (If-None-Match: *; {type(exc).__name__}), "
        "so several jobs cannot safely share one --out there; use a store that supports them (AWS S3, MinIO) "
        "or build into a local or shared-filesystem --out and copy it",
        path=loc,
    )


# --- local cache and mirrors of remote dataset roots -----------------------------------------


def cache_dir() -> Path:
    """labelgen's local cache: ``$LABELGEN_CACHE_DIR``, default ``~/.cache/labelgen`` (as the adapters')."""
    return Path(os.environ.get("LABELGEN_CACHE_DIR") or Path.home() / ".cache" / "labelgen")


_MIRROR_INDEX = ".labelgen-mirror.json"


def _walk(uri: str) -> Iterator[tuple[str, Stat]]:
    fs, base = remote_fs(uri)
    base = base.rstrip("/")
    try:
        found = fs.find(base, detail=True)
    except Exception as exc:
        raise _translated(exc, uri, "listing") from None
    for name, info in sorted(found.items()):
        if info.get("type") == "directory":
            continue
        rel = name[len(base) :].lstrip("/")
        if rel:
            yield rel, _remote_stat(info)


def mirror(uri: str, dest: Path | None = None, progress: bool = True, kind: str = "roots") -> Path:
    """A local copy of every object below ``uri`` (a dataset root, or a build for the audit), for
    code that reads local files; returns its folder (default ``cache_dir()/<kind>/<sha256 of the URI>[:16]``).

    Each file is downloaded to a writer-unique temporary and renamed, and its size and ETag are
    recorded in ``.labelgen-mirror.json``: a file already present with the size and ETag the store
    lists is not downloaded again, so an interrupted mirror resumes and a changed object is
    fetched anew; local files whose objects are gone are removed.
    """
    import secrets

    from tqdm import tqdm

    uri = str(location(uri))
    if dest is None:
        dest = cache_dir() / kind / hashlib.sha256(uri.encode()).hexdigest()[:16]
    dest.mkdir(parents=True, exist_ok=True)
    index_path = dest / _MIRROR_INDEX
    try:
        index = json.loads(index_path.read_text())
        if not isinstance(index, dict) or index.get("uri") != uri:
            index = {"uri": uri, "files": {}}
    except (FileNotFoundError, ValueError):
        index = {"uri": uri, "files": {}}
    files: dict[str, Any] = index.setdefault("files", {})
    listing = list(_walk(uri))
    if not listing:
        raise StorageError(f"{uri}: no objects below this prefix; check the --root URI", path=uri)
    todo = []
    for rel, st in listing:
        local = dest / rel
        have = files.get(rel)
        ok = (
            have is not None
            and have.get("size") == st.size
            and have.get("etag") == st.etag
            and local.is_file()
            and local.stat().st_size == st.size
        )
        if not ok:
            todo.append((rel, st))
    fs, base = remote_fs(uri)
    base = base.rstrip("/")
    with tqdm(
        total=sum(st.size for _, st in todo) or None,
        unit="B",
        unit_scale=True,
        desc=f"mirroring {uri}",
        disable=not progress or not todo,
        dynamic_ncols=True,
    ) as bar:
        for i, (rel, st) in enumerate(todo):
            local = dest / rel
            local.parent.mkdir(parents=True, exist_ok=True)
            tmp = local.with_name(f".{local.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")
            try:
                fs.get_file(f"{base}/{rel}", str(tmp))
                if tmp.stat().st_size != st.size:
                    raise StorageError(f"{uri}/{rel}: downloaded {tmp.stat().st_size} bytes, expected {st.size}")
                os.replace(tmp, local)
            except Exception as exc:
                raise _translated(exc, f"{uri}/{rel}", "downloading") from None
            finally:
                tmp.unlink(missing_ok=True)
            files[rel] = {"size": st.size, "etag": st.etag}
            bar.update(st.size)
            if i % 64 == 63:  # progress survives an interruption
                _write_index(index_path, index)
    present = {rel for rel, _ in listing}
    for rel in [r for r in files if r not in present]:
        (dest / rel).unlink(missing_ok=True)
        files.pop(rel)
    _write_index(index_path, index)
    return dest


def _write_index(path: Path, index: dict[str, Any]) -> None:
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(index, indent=0, sort_keys=True))
    os.replace(tmp, path)
