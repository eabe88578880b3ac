#!/usr/bin/env python3
"""Reads a `stereonav serve --record` file with the MCAP project's own Python reader
(`pip install mcap mcap-protobuf-support`), decoding every channel with the schemas the
file embeds: a check from outside our code that the recording is what it says.

    scripts/read_recording.py REC.mcap
"""
import sys, collections
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
path = sys.argv[1]
with open(path, "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    summary = reader.get_summary()
    print("channels:", sorted({(c.topic, summary.schemas[c.schema_id].name) for c in summary.channels.values()}))
    print("counts:", {summary.channels[k].topic + ":" + summary.schemas[summary.channels[k].schema_id].name: v for k, v in summary.statistics.channel_message_counts.items()})
    for m in reader.iter_metadata():
        print("metadata", m.name, {k: (v[:40] + "...") if len(v) > 40 else v for k, v in m.metadata.items()})
    seen = collections.Counter()
    for schema, channel, message, decoded in reader.iter_decoded_messages():
        if seen[channel.topic] < 1:
            kind = type(decoded).__name__
            if channel.topic.endswith("/result"):
                print(channel.topic, kind, "seq", decoded.sequence, "clusters", len(decoded.clusters), "path", decoded.path.length_m)
            elif channel.topic.endswith("/left"):
                print(channel.topic, kind, decoded.width, decoded.height, decoded.encoding)
            elif channel.topic.endswith("/frame"):
                print(channel.topic, kind, "seq", decoded.sequence, "camera fx", decoded.camera.fx)
            else:
                print(channel.topic, kind)
        seen[channel.topic] += 1
    print("decoded:", dict(seen))
