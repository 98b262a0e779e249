"""Helpers for the Foxglove tests: decoding the SDK's protobuf messages, and a client of Foxglove's WebSocket
protocol that subscribes to topics and collects what it receives.

The protocol is Foxglove's WebSocket protocol, ``foxglove.websocket.v1``; Foxglove's SDK names it
``foxglove.sdk.v1`` (the same messages under the new name) and accepts only that name in the handshake, so the
client offers both, as Foxglove's app does."""
from __future__ import annotations

import asyncio
import base64
import json
import struct
import time
from typing import Any

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01  # the binary opcode of a message on a subscription


def message_class(schema_name: str, file_descriptor_set: bytes) -> Any:
    """The protobuf message class of ``schema_name`` from the schema's serialized FileDescriptorSet."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    files = descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set).file
    pool = descriptor_pool.DescriptorPool()
    pending = list(files)
    while pending:  # a file goes in once the files it imports are there
        added = [f for f in pending if all(dep in {g.name for g in files if g not in pending} for dep in f.dependency)]
        if not added:
            raise ValueError(f"unresolvable imports in the schema of {schema_name}")
        for f in added:
            pool.Add(f)
            pending.remove(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


async def receive_topics(uri: str, wanted: list[str], count: int, timeout: float) -> dict[str, list[Any]]:
    """Connect to a Foxglove server at ``uri``, subscribe to the ``wanted`` topics as they are advertised and
    collect ``count`` decoded messages of each (``(log_time_ns, message)``); raises TimeoutError after
    ``timeout`` seconds. Also checks that the server agreed on one of Foxglove's subprotocol names."""
    from websockets.asyncio.client import connect

    received: dict[str, list[Any]] = {topic: [] for topic in wanted}
    subscriptions: dict[int, tuple[str, Any]] = {}
    deadline = time.monotonic() + timeout
    async with connect(uri, subprotocols=SUBPROTOCOLS, max_size=None) as socket:
        assert socket.subprotocol in SUBPROTOCOLS
        while any(len(v) < count for v in received.values()):
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"after {timeout} s: {({k: len(v) for k, v in received.items()})} messages "
                                   f"of {wanted}")
            try:
                frame = await asyncio.wait_for(socket.recv(), timeout=left)
            except asyncio.TimeoutError:
                continue
            if isinstance(frame, str):
                text = json.loads(frame)
                if text.get("op") == "advertise":
                    subscribe = []
                    for channel in text["channels"]:
                        if channel["topic"] in received:
                            sub_id = len(subscriptions) + 1
                            schema = base64.b64decode(channel["schema"])
                            subscriptions[sub_id] = (channel["topic"], message_class(channel["schemaName"], schema))
                            subscribe.append({"id": sub_id, "channelId": channel["id"]})
                    if subscribe:
                        await socket.send(json.dumps({"op": "subscribe", "subscriptions": subscribe}))
                continue
            if frame[0] != MESSAGE_DATA:
                continue
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            topic, cls = subscriptions[sub_id]
            received[topic].append((log_time, cls.FromString(frame[13:])))
    return received


async def server_info(uri: str, timeout: float) -> dict:
    """The ``serverInfo`` message a Foxglove server sends first, retrying the connection until ``timeout``."""
    from websockets.asyncio.client import connect

    deadline = time.monotonic() + timeout
    while True:
        try:
            async with connect(uri, subprotocols=SUBPROTOCOLS, max_size=None) as socket:
                while True:
                    text = json.loads(await asyncio.wait_for(socket.recv(), timeout=timeout))
                    if text.get("op") == "serverInfo":
                        return text
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
