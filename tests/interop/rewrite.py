"""Re-write an MCAP file with the Python `mcap` writer, as another tool would make it.

usage: rewrite.py SRC DST {lz4,zstd}

Copies the header profile, schemas, channels, metadata, attachments and messages (metadata and
attachments first, so a cut copy keeps them), with the Python writer's own chunking: one chunk
per MiB of records by default. Used by the tests of cut large chunks (tests/damaged.rs).
"""
import sys

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer


def main():
    src, dst, compression = sys.argv[1], sys.argv[2], sys.argv[3]
    kind = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}[compression]
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        w = Writer(out, compression=kind)
        w.start(profile=header.profile, library="python mcap rewrite (fieldcal tests)")
        for m in reader.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        for a in reader.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        schema_ids = {}
        for sid, s in summary.schemas.items():
            schema_ids[sid] = w.register_schema(s.name, s.encoding, s.data)
        channel_ids = {}
        for cid, c in summary.channels.items():
            channel_ids[cid] = w.register_channel(
                c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), c.metadata
            )
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            w.add_message(
                channel_ids[channel.id],
                message.log_time,
                message.data,
                message.publish_time,
                message.sequence,
            )
        w.finish()


if __name__ == "__main__":
    main()
