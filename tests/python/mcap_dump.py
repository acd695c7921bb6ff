"""Independent reader for mcr's episode files: decodes an MCAP with the Python `mcap` package and
`mcap-ros2-support` (which parse the ros2msg schemas themselves) and prints JSON: the profile,
metadata, per-topic schema / encoding / count, and sample decoded fields for the Rust test to
compare with its own reader.

  python mcap_dump.py FILE            an indexed (finished) file
  python mcap_dump.py FILE --stream   read front to back without the index (recovery check)
  python mcap_dump.py FILE --jpeg-sha256   also the sha256 of every CompressedImage's bytes, per topic
"""
import hashlib
import io
import json
import sys

import numpy as np
from mcap.reader import make_reader, NonSeekingReader
from mcap_ros2.decoder import DecoderFactory
from PIL import Image


def main():
    path = sys.argv[1]
    stream = "--stream" in sys.argv
    with open(path, "rb") as f:
        if stream:
            reader = NonSeekingReader(f, decoder_factories=[DecoderFactory()], record_size_limit=None)
        else:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
        # A non-seeking reader is spent by get_header(): read the profile only from indexed files.
        out = {"profile": None if stream else reader.get_header().profile, "topics": {}, "metadata": {}}
        if not stream:
            for m in reader.iter_metadata():
                out["metadata"][m.name] = dict(m.metadata)
        for schema, channel, message, ros in reader.iter_decoded_messages(log_time_order=not stream):
            t = out["topics"].setdefault(channel.topic, {"schema": schema.name, "schema_encoding": schema.encoding,
                                                         "message_encoding": channel.message_encoding, "count": 0,
                                                         "qos": "offered_qos_profiles" in channel.metadata,
                                                         "log_times": []})
            t["count"] += 1
            t["log_times"].append(message.log_time)
            if "--jpeg-sha256" in sys.argv and schema.name == "sensor_msgs/msg/CompressedImage":
                t.setdefault("sha256", []).append(hashlib.sha256(bytes(ros.data)).hexdigest())
            if t["count"] > 3 and channel.topic != "/mcr/action":
                continue
            sample = t.setdefault("samples", [])
            if schema.name == "sensor_msgs/msg/JointState":
                sample.append({"name": list(ros.name), "position": list(ros.position), "stamp_ns": ros.header.stamp.sec * 10**9 + ros.header.stamp.nanosec})
            elif schema.name == "std_msgs/msg/Float64MultiArray":
                sample.append({"data": list(ros.data), "label": ros.layout.dim[0].label if ros.layout.dim else ""})
            elif schema.name == "geometry_msgs/msg/PoseStamped":
                p, q = ros.pose.position, ros.pose.orientation
                sample.append({"position": [p.x, p.y, p.z], "orientation_xyzw": [q.x, q.y, q.z, q.w], "frame_id": ros.header.frame_id})
            elif schema.name == "sensor_msgs/msg/CompressedImage":
                img = np.asarray(Image.open(io.BytesIO(bytes(ros.data))).convert("RGB"))
                sample.append({"format": ros.format, "shape": list(img.shape), "mean": float(img.mean()), "frame_id": ros.header.frame_id})
            elif schema.name == "sensor_msgs/msg/Image":
                img = np.frombuffer(bytes(ros.data), dtype=np.uint8)
                sample.append({"encoding": ros.encoding, "width": ros.width, "height": ros.height, "mean": float(img.mean()), "frame_id": ros.header.frame_id})
            elif schema.name == "sensor_msgs/msg/CameraInfo":
                sample.append({"k": list(ros.k), "width": ros.width, "height": ros.height})
    print(json.dumps(out))


if __name__ == "__main__":
    main()
