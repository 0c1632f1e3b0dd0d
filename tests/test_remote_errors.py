"""Object storage when something is wrong: an endpoint nobody answers on, a bucket that does not
exist, commands that read only local folders. Every one is one line (``labelgen: error: ...``,
exit status 2) naming the URI and what to check, never a traceback; the Python API raises
:class:`~labelgen.errors.StorageError` / :class:`~labelgen.errors.ReaderError`."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest
from buildkit import nuscenes_build_args as _args
from click.testing import CliRunner
from s3kit import CREDENTIALS as MOTO_CREDENTIALS
from s3kit import moto_server

pytest.importorskip("moto.server", reason="moto[server] is not installed (pip install 'labelgen[test]')")
s3fs = pytest.importorskip("s3fs", reason="s3fs is not installed (pip install 'labelgen[remote]')")
boto3 = pytest.importorskip("boto3")

from labelgen import storage  # noqa: E402
from labelgen.cli import cli  # noqa: E402
from labelgen.errors import StorageError  # noqa: E402
from labelgen.reader import LabelSet, ReaderError  # noqa: E402

BUCKET = "labelgen-errors"
CREDENTIALS = {
    **MOTO_CREDENTIALS,
    "AWS_MAX_ATTEMPTS": "1",  # botocore: no retries, so that an endpoint that is down fails at once
}


def _env(monkeypatch, endpoint: str) -> None:
    for k, v in {**CREDENTIALS, "AWS_ENDPOINT_URL": endpoint}.items():
        monkeypatch.setenv(k, v)
    # fsspec caches filesystems by their arguments, not by the environment they were made in
    s3fs.S3FileSystem.clear_instance_cache()


@pytest.fixture
def endpoint_down(monkeypatch):
    """AWS_ENDPOINT_URL pointing at a port on 127.0.0.1 that nothing listens on."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    endpoint = f"http://127.0.0.1:{port}"
    _env(monkeypatch, endpoint)
    yield endpoint
    s3fs.S3FileSystem.clear_instance_cache()


@pytest.fixture(scope="module")
def moto_endpoint():
    with moto_server() as endpoint:
        yield endpoint


@pytest.fixture
def s3(monkeypatch, moto_endpoint):
    """A moto S3 server with one bucket (BUCKET, holding one object below ``other/``)."""
    _env(monkeypatch, moto_endpoint)
    client = boto3.client("s3")
    if BUCKET not in [b["Name"] for b in client.list_buckets()["Buckets"]]:
        client.create_bucket(Bucket=BUCKET)
        client.put_object(Bucket=BUCKET, Key="other/file.txt", Body=b"x")
    yield client
    s3fs.S3FileSystem.clear_instance_cache()


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    from labelgen.synthetic import generate_world

    root = tmp_path_factory.mktemp("errworld")
    return Path(generate_world(root, scenes=1, samples=1, seed=5, width=160, height=96, inject=False).root)


def _one_line_error(result, *needles: str) -> str:
    """The command failed with exit status 2 and one ``labelgen: error:`` line holding every needle."""
    text = result.output
    assert result.exit_code == 2, text
    assert "Traceback" not in text, text
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("labelgen: error: "), text
    for needle in needles:
        assert needle in lines[0], (needle, text)
    return lines[0]


# --- an endpoint that does not answer ----------------------------------------------------------


def test_build_into_an_unreachable_store_is_one_line(endpoint_down, world):
    result = CliRunner().invoke(cli, _args(world, "s3://bucket/x"))
    _one_line_error(result, "s3://bucket/x", "EndpointConnectionError", f"AWS_ENDPOINT_URL={endpoint_down}")


@pytest.mark.parametrize("command", ["verify", "ls"])
def test_verify_and_ls_of_an_unreachable_store_are_one_line(endpoint_down, command):
    result = CliRunner().invoke(cli, [command, "s3://bucket/x"])
    _one_line_error(result, "s3://bucket/x", "could not reach the store", f"AWS_ENDPOINT_URL={endpoint_down}")


def test_labelset_of_an_unreachable_store_raises_storage_error(endpoint_down):
    with pytest.raises(StorageError) as info:
        LabelSet("s3://bucket/x")
    message = str(info.value)
    assert "\n" not in message and "s3://bucket/x/manifest.json: reading failed" in message
    assert f"AWS_ENDPOINT_URL={endpoint_down}" in message
    # every storage operation on a URI, not only the reads
    for call in (
        lambda: storage.stat("s3://bucket/x/a"),
        lambda: storage.is_dir("s3://bucket/x"),
        lambda: storage.list_names("s3://bucket/x"),
        lambda: storage.put_bytes("s3://bucket/x/a", b"1"),
        lambda: storage.delete("s3://bucket/x/a"),
        lambda: storage.create_if_absent("s3://bucket/x/a", b"1"),
    ):
        with pytest.raises(StorageError, match="could not reach the store"):
            call()


class _FakeFS:
    """A filesystem raising what it is given from every call."""

    def __init__(self, exc: BaseException) -> None:
        self.exc = exc

    def cat_file(self, path: str, **kwargs: object) -> bytes:
        raise self.exc

    ls = info = cat_file


def test_store_exceptions_that_are_not_oserror_become_storage_errors_and_bugs_stay_bugs(monkeypatch):
    botocore_exceptions = pytest.importorskip("botocore.exceptions")

    def fake(exc):
        monkeypatch.setattr(storage, "remote_fs", lambda uri: (_FakeFS(exc), uri.split("://", 1)[1]))

    fake(botocore_exceptions.NoCredentialsError())
    with pytest.raises(StorageError, match=r"s3://b/k: reading failed \(NoCredentialsError: .*AWS_ACCESS_KEY_ID"):
        storage.read_bytes("s3://b/k")
    error = botocore_exceptions.ClientError({"Error": {"Code": "SlowDown", "Message": "slow"}}, "GetObject")
    fake(error)
    with pytest.raises(StorageError, match=r"s3://b/k: listing failed \(ClientError: .*SlowDown"):
        storage.is_dir("s3://b/k")
    fake(FileNotFoundError("b/k"))
    with pytest.raises(FileNotFoundError) as missing:
        storage.read_bytes("s3://b/k")
    assert not isinstance(missing.value, StorageError) and str(missing.value) == "s3://b/k"
    fake(KeyError("a bug"))
    with pytest.raises(KeyError):
        storage.read_bytes("s3://b/k")


class _DyingFile:
    """A remote file whose endpoint goes away after the open."""

    def read(self, *args: object) -> bytes:
        import botocore.exceptions

        raise botocore.exceptions.EndpointConnectionError(endpoint_url="http://127.0.0.1:1/b/k")

    seek = read

    def close(self) -> None:
        self.closed = True


def test_a_read_of_an_open_remote_file_that_fails_is_a_storage_error(monkeypatch):
    pytest.importorskip("botocore.exceptions")
    dying = _DyingFile()
    fs = _FakeFS(KeyError("unused"))
    fs.open = lambda path, mode, **kw: dying
    monkeypatch.setattr(storage, "remote_fs", lambda uri: (fs, uri.split("://", 1)[1]))
    with storage.open_input("s3://b/k") as fh:
        with pytest.raises(StorageError, match=r"s3://b/k: reading failed \(EndpointConnectionError"):
            fh.read(10)
        with pytest.raises(StorageError, match="could not reach the store"):
            fh.seek(0)
    assert dying.closed


# --- a bucket that does not exist ----------------------------------------------------------------


def test_missing_reason_tells_a_missing_bucket_from_a_missing_prefix(s3, tmp_path):
    assert "bucket 'nobucket' does not exist" in storage.missing_reason("s3://nobucket/x")
    reason = storage.missing_reason(f"s3://{BUCKET}/x")
    assert "no such prefix" in reason and "does not exist" not in reason
    assert storage.missing_reason(f"s3://{BUCKET}/other") is None
    assert storage.missing_reason(tmp_path) is None
    assert storage.missing_reason(tmp_path / "nope") == "no such folder"


def test_verify_names_a_missing_bucket(s3):
    result = CliRunner().invoke(cli, ["verify", "s3://nobucket/x"])
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert "bucket 'nobucket' does not exist" in result.output, result.output
    result = CliRunner().invoke(cli, ["verify", f"s3://{BUCKET}/x"])
    assert result.exit_code != 0
    assert "no such prefix" in result.output and "does not exist" not in result.output, result.output


def test_ls_names_a_missing_bucket(s3):
    _one_line_error(CliRunner().invoke(cli, ["ls", "s3://nobucket/x"]), "s3://nobucket/x: bucket 'nobucket' does not")
    _one_line_error(CliRunner().invoke(cli, ["ls", f"s3://{BUCKET}/x"]), "no such prefix")


def test_labelset_names_a_missing_bucket(s3):
    with pytest.raises(ReaderError, match="bucket 'nobucket' does not exist"):
        LabelSet("s3://nobucket/x")
    with pytest.raises(ReaderError, match="no such prefix"):
        LabelSet(f"s3://{BUCKET}/x")


# --- commands that read only local folders --------------------------------------------------------


@pytest.mark.parametrize("command", ["inspect", "calibrate"])
def test_inspect_and_calibrate_of_a_uri_say_they_read_a_local_folder(command):
    result = CliRunner().invoke(cli, [command, "s3://bucket/run"])
    _one_line_error(
        result,
        f"`labelgen {command}` reads a local build folder",
        "aws s3 sync s3://bucket/run ./run",
        f"labelgen {command} ./run",
    )
    assert "does not exist" not in result.output
    # a local folder that does not exist is still click's usage error
    assert CliRunner().invoke(cli, [command, "/no/such/build"]).exit_code == 2


def test_a_changed_endpoint_gets_a_filesystem_of_its_own(monkeypatch):
    # fsspec caches filesystems by their arguments: without the endpoint among them a process would
    # keep talking to the store it first used (seen when one test module's server replaced another's).
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:1")
    a, _ = storage.remote_fs("s3://bucket/x")
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:2")
    b, _ = storage.remote_fs("s3://bucket/x")
    assert a is not b
    assert storage.remote_fs("s3://bucket/y")[0] is b
