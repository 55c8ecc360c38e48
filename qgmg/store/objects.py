"""Small objects on S3 written only under a condition: the commit points of a run on S3.

pyarrow's S3 file system reads and lists a run's data, but it cannot make a put conditional. A
shard's manifest record, a run's run.json and its lock are the objects whose put must fail when
another writer got there first (``If-None-Match: *``) or changed them since they were read
(``If-Match: <ETag>``): S3 and S3-compatible stores do either check and the put as one step. This
module does those requests through botocore (the ``s3`` extra), puts every other file of an S3
run in one request, and lists a folder with each object's ETag, a stamp of its content that
pyarrow's listing does not show.

Credentials come from botocore's usual chain (``AWS_ACCESS_KEY_ID``/``AWS_SECRET_ACCESS_KEY``,
``AWS_PROFILE``, instance roles), the endpoint from ``AWS_ENDPOINT_URL_S3``/``AWS_ENDPOINT_URL``
or the URI's ``endpoint_override`` (with ``scheme``), as pyarrow's S3 file system reads them.
"""

from __future__ import annotations

import os
import time
from typing import Any
from urllib.parse import parse_qs, urlsplit

from qgmg.store.errors import StoreError

# Answers to a conditional request: the condition did not hold (412), another conditional write
# of the key is in flight (409, to be retried), the key is gone (If-Match on a deleted key).
_FAILED = ("PreconditionFailed", "412")
_CONFLICT = ("ConditionalRequestConflict", "409")
_MISSING = ("NoSuchKey", "404", "NotFound")
_UNSUPPORTED = ("NotImplemented", "501", "InvalidArgument", "InvalidRequest")
_CONFLICT_TRIES = 5
_BACKOFF_S, _BACKOFF_CAP_S = 0.1, 5.0  # our own retries (a body lost mid-read): base, cap
# The client's retry budget and timeouts. These are settings of the machine a driver runs on (as
# AWS_* are), not of a run: the client exists before run.json is read, so they are read from the
# environment, with these defaults. Each failed request is retried with botocore's standard
# mode (exponential backoff with jitter, capped at 20 s) up to ``max_attempts`` tries in all,
# drawing on a per-client token bucket that stops retrying when most recent requests failed.
S3_ENV = {
    "max_attempts": ("QGMG_S3_MAX_ATTEMPTS", 8),  # tries per request, the first included
    "connect_timeout_s": ("QGMG_S3_CONNECT_TIMEOUT_S", 10.0),
    "read_timeout_s": ("QGMG_S3_READ_TIMEOUT_S", 30.0),  # a stalled answer is retried after it
}


def is_s3(fs: Any) -> bool:
    """Whether ``fs`` is pyarrow's S3 file system."""
    import pyarrow.fs as pafs

    return isinstance(fs, getattr(pafs, "S3FileSystem", ()))


def split(path: str) -> tuple[str, str]:
    """(bucket, key) of a pyarrow S3 path ``bucket/key``."""
    bucket, _, key = path.partition("/")
    return bucket, key


class ObjectStore:
    """Conditional puts, ETag reads and listings on one S3 endpoint (paths are ``bucket/key``)."""

    def __init__(self, client: Any, uri: str):
        self.client, self.uri = client, uri

    @classmethod
    def for_uri(cls, uri: str, fs: Any) -> ObjectStore | None:
        """The object store behind an ``s3://`` run URI (None for any other file system)."""
        if not is_s3(fs):
            return None
        try:
            import botocore.config
            import botocore.session
        except ImportError:
            raise StoreError(
                f"{uri}: a run on S3 commits its shards with conditional puts, which need "
                "botocore: pip install 'qgmg[s3]'"
            ) from None
        query = {k: v[-1] for k, v in parse_qs(urlsplit(uri).query).items()}
        kwargs: dict[str, Any] = {}
        endpoint = query.get("endpoint_override")
        if endpoint:  # pyarrow's URI parameter; without it botocore reads AWS_ENDPOINT_URL*
            kwargs["endpoint_url"] = (
                endpoint if "://" in endpoint else f"{query.get('scheme', 'https')}://{endpoint}"
            )
        region = query.get("region") or getattr(fs, "region", "") or None
        if region:
            kwargs["region_name"] = region
        for ours, theirs in (
            ("access_key", "aws_access_key_id"),
            ("secret_key", "aws_secret_access_key"),
            ("session_token", "aws_session_token"),
        ):
            if query.get(ours):
                kwargs[theirs] = query[ours]
        session = botocore.session.get_session()
        # Timestamps are not used here; parsing each listed object's date costs a third of a
        # listing's time on the client (the AWS CLI keeps them as text the same way).
        factory = session.get_component("response_parser_factory")
        factory.set_parser_defaults(timestamp_parser=lambda text: text)
        if os.environ.get("AWS_PROFILE"):
            session.set_config_variable("profile", os.environ["AWS_PROFILE"])
        settings = client_settings()
        config = botocore.config.Config(
            retries={"mode": "standard", "total_max_attempts": settings["max_attempts"]},
            connect_timeout=settings["connect_timeout_s"],
            read_timeout=settings["read_timeout_s"],
            max_pool_connections=16,
        )
        return cls(session.create_client("s3", config=config, **kwargs), uri)

    # ---------------------------------------------------------------- plain requests

    def get(self, path: str) -> tuple[bytes, str] | None:
        """(content, ETag) of an object, or None if there is none."""
        bucket, key = split(path)
        tries = client_settings()["max_attempts"]
        for attempt in range(tries):
            try:
                resp = self.client.get_object(Bucket=bucket, Key=key)
                # botocore retries a request until its answer's headers arrive; a connection
                # lost while the body streams surfaces here, past its retries: read again.
                return resp["Body"].read(), resp["ETag"]
            except Exception as e:
                if _code(e) in _MISSING:
                    return None
                if attempt + 1 < tries and _broken_stream(e):
                    time.sleep(min(_BACKOFF_CAP_S, _BACKOFF_S * 2**attempt))
                    continue
                raise self._error("GET", path, e) from None
        return None  # unreachable: the last try returns or raises above

    def head(self, path: str) -> str | None:
        """The ETag of an object, or None if there is none."""
        bucket, key = split(path)
        try:
            return self.client.head_object(Bucket=bucket, Key=key)["ETag"]
        except Exception as e:
            if _code(e) in _MISSING:
                return None
            raise self._error("HEAD", path, e) from None

    def put(self, path: str, data: bytes) -> str:
        """Write an object in one request (all or nothing); returns its ETag."""
        bucket, key = split(path)
        try:
            return self.client.put_object(Bucket=bucket, Key=key, Body=bytes(data))["ETag"]
        except Exception as e:
            raise self._error("PUT", path, e) from None

    def list(self, folder: str) -> list[tuple[str, str, int]]:
        """(path, ETag, size) of every object directly in ``folder`` (one request per 1000)."""
        bucket, prefix = split(folder.rstrip("/"))
        prefix = prefix + "/" if prefix else ""
        out, token = [], None
        while True:
            kwargs = {"Bucket": bucket, "Prefix": prefix, "Delimiter": "/"}
            if token:
                kwargs["ContinuationToken"] = token
            try:
                resp = self.client.list_objects_v2(**kwargs)
            except Exception as e:
                if _code(e) == "NoSuchBucket":
                    return []
                raise self._error("LIST", folder, e) from None
            out += [
                (f"{bucket}/{o['Key']}", o["ETag"], int(o["Size"]))
                for o in resp.get("Contents", ())
            ]
            token = resp.get("NextContinuationToken")
            if not resp.get("IsTruncated") or not token:
                return out

    def delete_all(self, path: str) -> bool:
        """Delete the object ``path`` and every object under ``path/`` (a Zarr store), in one
        listing and one batch request per 1000; True if there was any. (pyarrow's deletes put a
        marker object in place of an emptied folder.)"""
        bucket, key = split(path.rstrip("/"))
        keys, token = [], None
        while True:
            kwargs = {"Bucket": bucket, "Prefix": key}
            if token:
                kwargs["ContinuationToken"] = token
            try:
                resp = self.client.list_objects_v2(**kwargs)
            except Exception as e:
                raise self._error("LIST", path, e) from None
            keys += [
                o["Key"]
                for o in resp.get("Contents", ())
                if o["Key"] == key or o["Key"].startswith(key + "/")  # not siblings "key2"
            ]
            token = resp.get("NextContinuationToken")
            if not resp.get("IsTruncated") or not token:
                break
        for i in range(0, len(keys), 1000):  # DeleteObjects takes at most 1000 keys
            batch = {"Objects": [{"Key": k} for k in keys[i : i + 1000]], "Quiet": True}
            try:
                resp = self.client.delete_objects(Bucket=bucket, Delete=batch)
            except Exception as e:
                raise self._error("DELETE", path, e) from None
            if resp.get("Errors"):
                err = resp["Errors"][0]
                raise OSError(f"{self.uri}: S3 DELETE {bucket}/{err.get('Key')} failed: {err}")
        return bool(keys)

    # ---------------------------------------------------------------- conditional requests

    def create(self, path: str, data: bytes) -> str | None:
        """Create an object only if there is none: its ETag, or None if one existed."""
        return self._conditional(path, data, IfNoneMatch="*")

    def replace(self, path: str, data: bytes, etag: str) -> str | None:
        """Overwrite an object only if its ETag is still ``etag``: the new ETag, or None if
        another writer changed (or removed) it since it was read."""
        return self._conditional(path, data, IfMatch=etag)

    def delete(self, path: str, etag: str | None = None) -> bool:
        """Delete an object (only if its ETag is still ``etag``, when given); True if the
        condition held (deleting a missing object unconditionally is not an error)."""
        bucket, key = split(path)
        kwargs = {"IfMatch": etag} if etag else {}
        try:
            self.client.delete_object(Bucket=bucket, Key=key, **kwargs)
            return True
        except Exception as e:
            if _code(e) in _FAILED or (etag and _code(e) in _MISSING):
                return False
            raise self._error("DELETE", path, e) from None

    def _conditional(self, path: str, data: bytes, **condition: str) -> str | None:
        bucket, key = split(path)
        body = bytes(data)
        for attempt in range(_CONFLICT_TRIES):
            try:
                return self.client.put_object(Bucket=bucket, Key=key, Body=body, **condition)[
                    "ETag"
                ]
            except Exception as e:
                code = _code(e)
                if code in _CONFLICT and attempt + 1 < _CONFLICT_TRIES:
                    time.sleep(0.05 * 2**attempt)  # another conditional put of it is in flight
                    continue
                if code in _FAILED or code in _CONFLICT or code in _MISSING:
                    # A retried request whose first try went through fails its own condition:
                    # the object then holds exactly our bytes (every commit's bytes are unique).
                    now = self.get(path)
                    return now[1] if now is not None and now[0] == body else None
                if code in _UNSUPPORTED:
                    raise StoreError(
                        f"{self.uri}: the object store refused a conditional put of {path} "
                        f"({code}); a run on it needs If-None-Match/If-Match puts (AWS S3, "
                        "MinIO and most S3-compatible stores have them)"
                    ) from None
                raise self._error("PUT", path, e) from None
        return None  # unreachable: the last conflict returns above

    def _error(self, what: str, path: str, e: Exception) -> OSError:
        return OSError(f"{self.uri}: S3 {what} {path} failed: {e}")


def client_settings() -> dict[str, Any]:
    """The S3 client's retry budget and timeouts: ``S3_ENV``'s defaults or the environment's."""
    out: dict[str, Any] = {}
    for name, (var, default) in S3_ENV.items():
        raw = os.environ.get(var)
        if raw is None or not raw.strip():
            out[name] = default
            continue
        try:
            value = type(default)(raw)
        except ValueError:
            value = None
        if value is None or value <= 0 or (name == "max_attempts" and value > 50):
            kind = "an integer in 1..50" if name == "max_attempts" else "a positive number"
            raise StoreError(f"{var}={raw!r}: expected {kind} (default {default})")
        out[name] = value
    return out


def _broken_stream(e: Exception) -> bool:
    """Whether ``e`` is a connection lost while an answer's body was read (safe to re-read)."""
    import botocore.exceptions as bx
    import urllib3.exceptions as ux

    kinds = (bx.HTTPClientError, bx.ConnectionError, bx.IncompleteReadError, ux.HTTPError)
    return isinstance(e, (*kinds, ConnectionError))


def _code(e: Exception) -> str | None:
    """The S3 error code of a botocore ClientError (or its HTTP status), else None."""
    resp = getattr(e, "response", None)
    if not isinstance(resp, dict):
        return None
    code = (resp.get("Error") or {}).get("Code")
    if code:
        return str(code)
    status = (resp.get("ResponseMetadata") or {}).get("HTTPStatusCode")
    return str(status) if status else None
