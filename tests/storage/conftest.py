"""Fixtures for the storage tests: the loopback S3 server and s3fs cache hygiene."""

from __future__ import annotations

import pytest

from tests.support.s3server import reset_s3fs_listings, s3_bucket, s3_private_server, s3_server

__all__ = ["s3_bucket", "s3_private_server", "s3_server"]


@pytest.fixture(autouse=True)
def _no_s3fs_listing_leaks():
    """No test sees another's s3fs listings cache (the cached instances themselves are kept:
    making a new client costs ~0.2 s; private servers drop theirs at teardown)."""
    reset_s3fs_listings()
    yield
    reset_s3fs_listings()
