"""Reading MCAP files the way a third party would: protobuf classes built only from the schema
stored in the file, JSON checked against the JSON schema stored in the file."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import jsonschema
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader


def read_messages(path: Path, file_order: bool = False) -> list:
    with open(path, "rb") as f:
        reader = make_reader(f)
        return list(reader.iter_messages(log_time_order=not file_order))


def proto_class(schema):
    """A message class built only from the FileDescriptorSet stored in the file."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    pending = {fd.name: fd for fd in fds.file}

    def add(name: str) -> None:
        fd = pending.pop(name, None)
        if fd is None:
            return
        for dep in fd.dependency:
            add(dep)
        pool.Add(fd)

    while pending:
        add(next(iter(pending)))
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def decode_protobuf(messages) -> dict[str, list[tuple[int, object]]]:
    """Every protobuf message, decoded with its stored schema: topic -> [(log_time, message)]."""
    classes: dict[int, type] = {}
    out: dict[str, list[tuple[int, object]]] = defaultdict(list)
    for schema, channel, message in messages:
        if channel.message_encoding != "protobuf":
            continue
        assert schema.encoding == "protobuf" and schema.name.startswith("foxglove.")
        cls = classes.setdefault(schema.id, proto_class(schema))
        obj = cls()
        obj.ParseFromString(message.data)
        out[channel.topic].append((message.log_time, obj))
    return out


def validate_json(messages) -> dict[str, list[dict]]:
    """Every JSON message, validated against its stored JSON schema: topic -> [objects]."""
    validators = {}
    out: dict[str, list[dict]] = defaultdict(list)
    for schema, channel, message in messages:
        if channel.message_encoding != "json":
            continue
        assert schema.encoding == "jsonschema"
        if schema.id not in validators:
            stored = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(stored)
            validators[schema.id] = jsonschema.Draft202012Validator(stored)
        obj = json.loads(message.data)
        validators[schema.id].validate(obj)
        out[channel.topic].append(obj)
    return out


def layout_panels_placed(layout: dict) -> set[str]:
    """The panel ids placed in a Foxglove layout's split tree."""
    placed, stack = set(), [layout["layout"]]
    while stack:
        node = stack.pop()
        if isinstance(node, str):
            placed.add(node)
        else:
            stack.extend([node["first"], node["second"]])
    return placed
