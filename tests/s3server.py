"""A real S3 API server on localhost for the tests: moto's standalone server in a thread of the test process.

Our code reaches it over HTTP exactly as it reaches MinIO or AWS (boto3, SigV4, path-style addressing), so
nothing of ours is mocked; worker processes started by a test reach it the same way (``s3_env``).
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from tests.conftest import IN_CI

S3_ENV_CLEARED = ("AWS_PROFILE", "AWS_SESSION_TOKEN", "AWS_ENDPOINT_URL_S3", "AWS_SECURITY_TOKEN")


def s3_env(endpoint: str) -> dict[str, str]:
    """The standard AWS variables pointing boto3 at ``endpoint``, with no config file or profile in play."""
    return {
        "AWS_ENDPOINT_URL": endpoint,
        "AWS_ACCESS_KEY_ID": "leafgrow-test",
        "AWS_SECRET_ACCESS_KEY": "leafgrow-test-secret",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_CONFIG_FILE": "/nonexistent/leafgrow-aws-config",
        "AWS_SHARED_CREDENTIALS_FILE": "/nonexistent/leafgrow-aws-credentials",
    }


@contextmanager
def moto_server() -> Iterator[str]:
    """Start moto's S3 server on a free port of 127.0.0.1; yields its endpoint URL."""
    try:
        from moto.server import ThreadedMotoServer
    except ImportError:
        msg = 'moto[server] is not installed (pip install -e ".[dev]")'
        if IN_CI:
            pytest.fail(msg)
        pytest.skip(msg)
    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # no line per request in the test output
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    try:
        yield f"http://{host}:{port}"
    finally:
        server.stop()


def raw_client(endpoint: str):  # noqa: ANN201 (a boto3 S3 client)
    """A boto3 client of the test's own, to look at the bucket from outside the storage adapter."""
    import boto3
    from botocore.config import Config

    env = s3_env(endpoint)
    return boto3.session.Session().client(
        "s3",
        endpoint_url=endpoint,
        aws_access_key_id=env["AWS_ACCESS_KEY_ID"],
        aws_secret_access_key=env["AWS_SECRET_ACCESS_KEY"],
        region_name=env["AWS_DEFAULT_REGION"],
        config=Config(s3={"addressing_style": "path"}),
    )


def new_bucket(endpoint: str) -> str:
    name = f"leafgrow-{uuid.uuid4().hex[:12]}"
    raw_client(endpoint).create_bucket(Bucket=name)
    return name
