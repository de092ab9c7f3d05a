"""Object-level reads and writes that stay correct while other workers write the same keys.

* :func:`read_object` reads one S3 object as one version of it, however many requests the
  read takes. s3fs splits a read of an object over its block size (50 MiB) into ranged GETs;
  if the object is replaced between them, the bytes would be half of each version. Here every
  ranged GET names the version the read began with: its ``VersionId`` where the bucket keeps
  versions, else its ETag (``If-Match``, and the ETag of every answer compared, since some
  servers ignore the header). A read whose object changed under it starts again from the new
  version, a few times, then fails as a storage error (transient: a retry reads it whole).
* :func:`holds` says whether a key already holds exactly some bytes, so a content-addressed
  write can be skipped (``ArtifactStore.put_content``): only a whole object with those bytes
  counts, never a part of one.

See docs/storage.md ("Reads pinned to one version", "Content-addressed writes").
"""

from __future__ import annotations

import errno
import hashlib
import logging
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

READ_ATTEMPTS = 3
"""Reads of an object that keeps changing under its reader, before it is an error."""

_warned_unpinned: set[str] = set()


class ObjectChanged(OSError):
    """The object was replaced while it was being read."""


@dataclass(frozen=True)
class Pin:
    """What one version of an object is known by: its size and version id or ETag."""

    bucket: str
    key: str
    size: int
    version_id: str | None
    etag: str | None

    def request(self) -> dict[str, str]:
        """The GET arguments that ask for this version and no other."""
        if self.version_id:
            return {"VersionId": self.version_id}
        return {"IfMatch": self.etag} if self.etag else {}


def is_s3_filesystem(fs: Any) -> bool:
    protocol = getattr(fs, "protocol", ())
    return bool({"s3", "s3a"} & set([protocol] if isinstance(protocol, str) else protocol))


def pin_object(fs: Any, path: str, info: dict[str, Any] | None = None) -> Pin:
    """The version of ``path`` a read starts from (one HEAD unless ``info`` is that HEAD's answer)."""
    info = fs.info(path) if info is None else info
    bucket, key, _ = fs.split_path(path)
    version = info.get("VersionId")
    return Pin(
        bucket=bucket,
        key=key,
        size=int(info.get("size") or 0),
        version_id=None if version in (None, "", "null") else str(version),
        etag=info.get("ETag") or None,
    )


def read_range(fs: Any, pin: Pin, start: int | None = None, end: int | None = None) -> bytes:
    """Bytes ``[start, end)`` of the pinned version; without a range, the whole object as one
    GET answers it (that version, or a newer one of its size where the store keeps no versions).

    Raises:
        ObjectChanged: the object is no longer that version (and the store keeps no other).
    """
    from fsspec.asyn import sync

    ranged = {} if start is None else {"Range": f"bytes={start}-{(pin.size if end is None else end) - 1}"}
    # One GET of the whole object answers with one whole version, the pinned one or a newer:
    # only reads in ranges must all be of the version the first range was. Refusing a newer
    # whole answer of the size the caller checked would fail readers of a key that is
    # rewritten faster than they read it.
    whole_newer_is_fine = start is None and not pin.version_id
    request = {} if whole_newer_is_fine else pin.request()

    async def get() -> bytes:
        try:
            answer = await fs._call_s3("get_object", Bucket=pin.bucket, Key=pin.key, **request, **ranged)
        except OSError as error:
            if precondition_failed(error):
                raise ObjectChanged(errno.ESTALE, f"{pin.bucket}/{pin.key} changed while it was read") from error
            raise
        try:
            if whole_newer_is_fine and int(answer.get("ContentLength", -1)) == pin.size:
                return await answer["Body"].read()
            if whole_newer_is_fine:
                raise ObjectChanged(errno.ESTALE, f"{pin.bucket}/{pin.key} changed size while it was read")
            if not pin.version_id and pin.etag and answer.get("ETag") and answer["ETag"] != pin.etag:
                raise ObjectChanged(errno.ESTALE, f"{pin.bucket}/{pin.key} changed while it was read")
            return await answer["Body"].read()
        finally:
            answer["Body"].close()

    return sync(fs.loop, get)


def read_object(fs: Any, path: str, *, chunk: int | None = None, info: dict[str, Any] | None = None) -> bytes:
    """The whole of one version of the S3 object at ``path``: one GET up to ``chunk`` bytes
    (s3fs's block size by default), ranged GETs of that size beyond, all of the same version.

    Raises:
        FileNotFoundError: no such object.
        ObjectChanged: it changed under :data:`READ_ATTEMPTS` reads in a row.
    """
    size: int = chunk or int(getattr(fs, "default_block_size", 50 * 2**20))
    for attempt in range(READ_ATTEMPTS):
        pin = pin_object(fs, path, info if attempt == 0 else None)
        if not pin.version_id and not pin.etag and path not in _warned_unpinned:
            _warned_unpinned.add(path)
            log.warning("%s: the server gives neither a version id nor an ETag; a read in ranges is not pinned", path)
        try:
            if pin.size <= size:
                return read_range(fs, pin)
            return b"".join(
                read_range(fs, pin, start, min(start + size, pin.size)) for start in range(0, pin.size, size)
            )
        except ObjectChanged:
            if attempt == READ_ATTEMPTS - 1:
                raise
            log.info("%s changed while it was read; reading the new version", path)
    raise AssertionError("unreachable")


def holds(fs: Any, path: str, data: bytes) -> bool:
    """True when ``path`` is a whole object whose bytes are ``data``.

    One HEAD (or ``stat``): a missing key, a directory or another size is False. Then the ETag,
    where it is the MD5 of the bytes (a single-part PUT without KMS), decides without a read;
    otherwise the stored bytes are read and compared. A partial object never counts: local
    writes land by rename, an S3 PUT is whole or absent, and the comparison is of content.
    """
    try:
        info = fs.info(path)
    except FileNotFoundError:
        return False
    if info.get("type") == "directory" or int(info.get("size", -1)) != len(data):
        return False
    etag = str(info.get("ETag") or "").strip('"')
    if len(etag) == 32 and etag == hashlib.md5(data, usedforsecurity=False).hexdigest():
        return True
    try:
        stored = read_object(fs, path, info=info) if is_s3_filesystem(fs) else fs.cat_file(path)
    except FileNotFoundError:
        return False
    return bool(stored == data)


def precondition_failed(error: BaseException) -> bool:
    """True when an S3 conditional request was refused (HTTP 412), however s3fs wrapped it."""
    seen: BaseException | None = error
    while seen is not None:
        if isinstance(seen, FileExistsError):
            return True
        response = getattr(seen, "response", None)
        if isinstance(response, dict):
            code = str(response.get("Error", {}).get("Code", ""))
            status = response.get("ResponseMetadata", {}).get("HTTPStatusCode")
            if code in ("PreconditionFailed", "412") or status == 412:
                return True
        if isinstance(seen, OSError) and seen.errno == errno.EINVAL and "pre-condition" in str(seen).lower():
            return True
        seen = seen.__cause__ or seen.__context__
    return False
