"""The recorder service: `recorder` records a rig's Zenoh streams to MCAP (raw msgpack for replay
plus a Foxglove view), `recorder replay | info | recover` work on the files.

Modules: `cli` (the command line), `recorder` (Zenoh -> bounded queue -> writer thread),
`view` (handtrack messages -> foxglove.* protobuf and JSON), `jsonschemas` (the JSON
channels' schemas), `mcapio` (crash-safe writing, info, recover), `replay`.
"""
