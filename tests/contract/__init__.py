"""Snapshots of flexrig's public contract (REST API, CLI, ``--record`` CSV header, WebSocket
hello) and the code that extracts and compares them: :mod:`.extract` (its docstring says what
is recorded and the rule). Update the snapshot files: ``python3 -m tests.contract --update``."""
