"""rclpy as the wire-format reference. Reads JSON from stdin: {"encode": [[type, fields], ...],
"decode": [[type, hex], ...]}. Prints JSON: "encoded" (hex of serialize_message for each
message built from its fields) and "decoded" (each hex deserialized, as nested fields)."""
import json
import sys

from rclpy.serialization import deserialize_message, serialize_message
from geometry_msgs.msg import PoseStamped, TwistStamped
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String, UInt64

ELEMENTS = {"dim": MultiArrayDimension}
TYPES = {t.__name__: t for t in [Image, CompressedImage, CameraInfo, JointState, PoseStamped, TwistStamped, Float64MultiArray, UInt64, String]}


def build(cls, fields):
    msg = cls()
    for name, value in fields.items():
        current = getattr(msg, name)
        if isinstance(value, dict):
            setattr(msg, name, build(type(current), value))
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            setattr(msg, name, [build(ELEMENTS[name], v) for v in value])
        elif name == "data" and cls in (Image, CompressedImage):
            setattr(msg, name, bytes(value))
        else:
            setattr(msg, name, value)
    return msg


def fields(msg):
    if hasattr(msg, "get_fields_and_field_types"):
        return {n: fields(getattr(msg, n)) for n in msg.get_fields_and_field_types()}
    if isinstance(msg, (bytes, bytearray)):
        return list(msg)
    if hasattr(msg, "tolist"):
        return msg.tolist()
    if isinstance(msg, (list, tuple)):
        return [fields(m) for m in msg]
    return msg


req = json.load(sys.stdin)
out = {
    "encoded": [serialize_message(build(TYPES[t], f)).hex() for t, f in req["encode"]],
    "decoded": [fields(deserialize_message(bytes.fromhex(h), TYPES[t])) for t, h in req["decode"]],
}
print(json.dumps(out))
