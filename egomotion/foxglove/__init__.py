"""A run in Foxglove: recorded as MCAP and live over Foxglove's WebSocket server, with Foxglove's SDK.

- :mod:`.channels`: the topics, schemas and frames, and how one frame pair becomes their messages (shared);
- :mod:`.recording`: ``run.mcap`` (``egomotion run --mcap``, the batch service's jobs);
- :mod:`.live`: the live server (``egomotion stream --foxglove``, the worker's ``foxglove`` setting, ``serve``);
- :mod:`.layout`: the Foxglove layout that shows them (docs/foxglove-layout.json);
- :mod:`.address`: ``HOST:PORT`` of the live server.

docs/foxglove.md describes them. Foxglove's SDK is imported only where a recording or a server is made.
"""
