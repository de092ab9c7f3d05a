"""S3 storage options, for ``s3://`` datasets and artifact stores alike.

:func:`storage_options` is the one place a URL's fsspec options are decided (a storage block's,
the run's, or the environment's); :func:`url_to_fs` is what readers and stores open URLs with.

Any S3-compatible server works through an endpoint URL (MinIO, Ceph, ``rclone serve s3``, ...).
Credentials come from the environment and never appear in a log line: the options object's
``repr`` masks them, and :class:`~scenecomplete.storage.ArtifactStore` prints only its URL.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import fsspec

from scenecomplete.errors import ConfigError

# Checked in order; the first one set wins. The project's own variable overrides the AWS ones so
# a user can point scenecomplete at a local server without changing other AWS tools.
ENDPOINT_VARIABLES = ("SCENECOMPLETE_S3_ENDPOINT", "AWS_ENDPOINT_URL_S3", "AWS_ENDPOINT_URL")
REGION_VARIABLES = ("AWS_REGION", "AWS_DEFAULT_REGION")

_SECRET_FIELDS = ("secret", "token")
_MASK = "***"


def _mask_key(value: Any) -> str:
    text = str(value)
    return f"{_MASK}{text[-4:]}" if len(text) > 8 else _MASK


def _mask_url(url: str) -> str:
    """An endpoint URL with any ``user:password@`` part hidden."""
    try:
        parts = urlsplit(url)
    except ValueError:
        return _MASK
    if parts.username is None and parts.password is None:
        return url
    host = parts.hostname or ""
    if parts.port is not None:
        host = f"{host}:{parts.port}"
    return urlunsplit((parts.scheme, f"{_MASK}@{host}", parts.path, parts.query, parts.fragment))


def masked(options: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of s3fs storage options safe to print: secrets, tokens and key ids are masked."""
    shown: dict[str, Any] = {}
    for name, value in options.items():
        if name in _SECRET_FIELDS and value is not None:
            shown[name] = _MASK
        elif name == "key" and value is not None:
            shown[name] = _mask_key(value)
        elif name == "endpoint_url" and isinstance(value, str):
            shown[name] = _mask_url(value)
        elif isinstance(value, Mapping):
            shown[name] = masked(value)
        else:
            shown[name] = value
    return shown


class S3Options(dict):
    """s3fs storage options (a plain ``dict`` to fsspec) whose ``repr`` never shows a secret.

    Pass it as ``storage_options`` or unpack it (``**options``). A copy made with ``dict(...)``
    is an ordinary dict again and prints in full; keep the original where it may be logged.
    """

    def __repr__(self) -> str:
        return f"S3Options({masked(self)!r})"

    __str__ = __repr__

    def __reduce__(self):  # pickles as S3Options, so a copy in a worker still masks
        return (S3Options, (dict(self),))


def s3_options_from_env(environ: Mapping[str, str] | None = None) -> S3Options:
    """Build s3fs storage options from environment variables.

    Reads ``SCENECOMPLETE_S3_ENDPOINT`` (else ``AWS_ENDPOINT_URL_S3``, else ``AWS_ENDPOINT_URL``),
    ``AWS_ACCESS_KEY_ID`` + ``AWS_SECRET_ACCESS_KEY`` (+ ``AWS_SESSION_TOKEN``) and ``AWS_REGION``
    (else ``AWS_DEFAULT_REGION``). Unset variables are left out, so s3fs falls back to its own
    credential chain (profiles, instance roles). Empty values count as unset.

    Directory listings are not cached (``use_listings_cache=False``): the store is shared by many
    workers, and a cached listing would hide an artifact another worker has just written.

    Raises:
        ConfigError: an endpoint that is not an ``http(s)://`` URL, or only one half of a key pair.
    """
    env = os.environ if environ is None else environ

    def first(names: tuple[str, ...]) -> tuple[str, str] | None:
        for name in names:
            value = (env.get(name) or "").strip()
            if value:
                return name, value
        return None

    options = S3Options(use_listings_cache=False)

    endpoint = first(ENDPOINT_VARIABLES)
    if endpoint is not None:
        name, url = endpoint
        try:
            parts = urlsplit(url)
            valid = parts.scheme in ("http", "https") and bool(parts.hostname)
        except ValueError:
            valid = False
        if not valid:
            raise ConfigError(f"{name} must be an http:// or https:// URL, got {_mask_url(url)!r}")
        options["endpoint_url"] = url

    key = (env.get("AWS_ACCESS_KEY_ID") or "").strip()
    secret = (env.get("AWS_SECRET_ACCESS_KEY") or "").strip()
    if bool(key) != bool(secret):
        missing = "AWS_SECRET_ACCESS_KEY" if key else "AWS_ACCESS_KEY_ID"
        present = "AWS_ACCESS_KEY_ID" if key else "AWS_SECRET_ACCESS_KEY"
        raise ConfigError(f"{present} is set but {missing} is not: set both or neither")
    if key:
        options["key"] = key
        options["secret"] = secret
        token = (env.get("AWS_SESSION_TOKEN") or "").strip()
        if token:
            options["token"] = token

    region = first(REGION_VARIABLES)
    if region is not None:
        options["client_kwargs"] = {"region_name": region[1]}

    return options


# --------------------------------------------------------------------------- one resolver
_RUN_OPTIONS: ContextVar[S3Options | None] = ContextVar("scenecomplete_s3_options", default=None)


def is_s3_url(url: str) -> bool:
    """True for ``s3://`` and ``s3a://`` URLs."""
    return fsspec.core.split_protocol(str(url))[0] in ("s3", "s3a")


def storage_options(
    url: str, s3: Mapping[str, Any] | None = None, environ: Mapping[str, str] | None = None
) -> S3Options:
    """The fsspec options for ``url``, the same for a dataset being read and a store being written.

    For an ``s3://`` URL, the first of: ``s3`` (a storage block's options, say), the options of
    the run in progress (:func:`s3_options_scope`), the environment (:func:`s3_options_from_env`).
    Any other URL gets none: local paths and ``memory://`` take no options.
    """
    if not is_s3_url(url):
        return S3Options()
    chosen = s3 if s3 is not None else _RUN_OPTIONS.get()
    options = S3Options(chosen) if chosen is not None else s3_options_from_env(environ)
    options.setdefault("use_listings_cache", False)
    return options


def url_to_fs(url: str) -> tuple[Any, str]:
    """``fsspec.core.url_to_fs`` with :func:`storage_options`: every reader of the library opens URLs here."""
    return fsspec.core.url_to_fs(str(url), **storage_options(str(url)))


@contextmanager
def s3_options_scope(options: Mapping[str, Any] | None) -> Iterator[None]:
    """Inside the block (and the threads a task runner starts from it), ``s3://`` URLs use ``options``.

    A flow run enters it with its storage block's options, so a dataset on the same server as the
    results is read with the same endpoint and key pair; ``None`` leaves the current scope as it is.
    """
    if options is None:
        yield
        return
    token = _RUN_OPTIONS.set(S3Options(options))
    try:
        yield
    finally:
        _RUN_OPTIONS.reset(token)
