"""The client refuses replies of a schema it does not speak (a real Zenoh peer on loopback
answering ``info`` as a future service would)."""

from __future__ import annotations

import pytest
import zenoh

from clients.client import BrdpnClient, ServiceError
from service import wire
from service.local import endpoint, free_port
from service.zconf import zenoh_config


@pytest.mark.parametrize(
    "body", [{"schema_version": 2, "service_version": "9"}, [1, 2], b"\xc1 not msgpack"]
)
def test_a_reply_of_another_schema_raises(body: object) -> None:
    port = free_port()
    with zenoh.open(zenoh_config(None, listen=(endpoint(port),))) as peer:
        keys = wire.Keys(wire.PROTOCOL)
        q = peer.declare_queryable(
            keys.info(),
            lambda query: query.reply(
                query.key_expr, body if isinstance(body, bytes) else wire.packb(body)
            ),
        )
        try:
            with (
                BrdpnClient(connect=[endpoint(port)], timeout=10) as c,
                pytest.raises(ServiceError) as e,
            ):
                c.info()
        finally:
            q.undeclare()
    assert e.value.code in ("unsupported_schema", "bad_request")
    assert "reply on" in e.value.message
