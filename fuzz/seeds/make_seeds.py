#!/usr/bin/env python3
"""Writes the fuzz targets' seed inputs (stdlib only) into fuzz/corpus/<target>/ from the test
fixtures: message payloads out of the ROS 2 .db3 (CDR) and the uncompressed ROS 1 bag, hand-made
protobuf and JSON messages, small MCAP logs, the bags and the ROS 2 bag folders.
Run from the repository root: python3 fuzz/seeds/make_seeds.py
"""
import hashlib, json, os, re, sqlite3, struct

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FIX = os.path.join(ROOT, "tests", "fixtures")
OUT = os.path.join(ROOT, "fuzz", "corpus")


def put(target, data):
    d = os.path.join(OUT, target)
    os.makedirs(d, exist_ok=True)
    name = hashlib.sha1(data).hexdigest()
    with open(os.path.join(d, name), "wb") as f:
        f.write(data)



# --- CDR: message rows of the ROS 2 .db3 fixtures (a few per topic)
for bag in ["ros2_db3_defs", "ros2_db3_nodefs"]:
    folder = os.path.join(FIX, "bags", bag)
    db = [f for f in os.listdir(folder) if f.endswith(".db3")][0]
    con = sqlite3.connect(os.path.join(folder, db))
    for topic_id, in con.execute("select id from topics"):
        for data, in con.execute(
            "select data from messages where topic_id = ? limit 2", (topic_id,)
        ):
            if len(data) < 40000:
                put("msg_cdr", bytes(data))


# --- ROS 1: message data records of the uncompressed bag
def ros1_records(buf, pos=0, end=None):
    end = len(buf) if end is None else end
    while pos + 8 <= end:
        (hl,) = struct.unpack_from("<I", buf, pos)
        header = buf[pos + 4 : pos + 4 + hl]
        (dl,) = struct.unpack_from("<I", buf, pos + 4 + hl)
        data = buf[pos + 8 + hl : pos + 8 + hl + dl]
        fields = {}
        i = 0
        while i + 4 <= len(header):
            (fl,) = struct.unpack_from("<I", header, i)
            k, _, v = header[i + 4 : i + 4 + fl].partition(b"=")
            fields[k] = v
            i += 4 + fl
        yield fields, data
        pos += 8 + hl + dl


bag = open(os.path.join(FIX, "bags", "depth_none.bag"), "rb").read()
first = bag.index(b"\n") + 1
seen = {}
for fields, data in ros1_records(bag, first):
    if fields.get(b"op") == b"\x05":
        for f2, d2 in ros1_records(data):
            if f2.get(b"op") == b"\x02":
                conn = f2.get(b"conn")
                if seen.get(conn, 0) < 2:
                    seen[conn] = seen.get(conn, 0) + 1
                    put("msg_ros1", d2)


# --- protobuf: foxglove.RawImage and foxglove.CameraCalibration, by hand
def varint(n):
    out = b""
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out += bytes([b | 0x80])
        else:
            return out + bytes([b])


def key(field, wire):
    return varint(field << 3 | wire)


def ld(field, data):
    return key(field, 2) + varint(len(data)) + data


def vi(field, n):
    return key(field, 0) + varint(n)


ts = vi(1, 1700000000) + vi(2, 5000)
for enc, bpp, px in [(b"32FC1", 4, struct.pack("<f", 1.5)), (b"16UC1", 2, struct.pack("<H", 1500))]:
    w, h = 4, 3
    img = ld(1, ts) + vi(2, w) + vi(3, h) + ld(4, enc) + vi(5, w * bpp) + ld(6, px * (w * h)) + ld(7, b"cam")
    put("msg_protobuf", img)
k = struct.pack("<9d", 500, 0, 320, 0, 500, 240, 0, 0, 1)
r = struct.pack("<9d", 1, 0, 0, 0, 1, 0, 0, 0, 1)
p = struct.pack("<12d", 500, 0, 320, 0, 0, 500, 240, 0, 0, 0, 1, 0)
cal = (ld(1, ts) + vi(2, 640) + vi(3, 480) + ld(4, b"plumb_bob") + ld(5, struct.pack("<5d", 0, 0, 0, 0, 0))
       + ld(6, k) + ld(7, r) + ld(8, p) + ld(9, b"cam"))
put("msg_protobuf", cal)
put("msg_protobuf", json.dumps({"timestamp": {"sec": 1, "nsec": 2}, "frame_id": "cam", "width": 2,
    "height": 1, "encoding": "16UC1", "step": 4, "data": "AAECAw=="}).encode())
put("msg_protobuf", json.dumps({"timestamp": {"sec": 1, "nsec": 2}, "frame_id": "cam", "width": 640,
    "height": 480, "distortion_model": "plumb_bob", "D": [0, 0, 0, 0, 0],
    "K": [500, 0, 320, 0, 500, 240, 0, 0, 1], "R": [1, 0, 0, 0, 1, 0, 0, 0, 1],
    "P": [500, 0, 320, 0, 0, 500, 240, 0, 0, 0, 1, 0]}).encode())

# --- MCAP: the interop fixtures and a few small conformance files
for name in sorted(os.listdir(os.path.join(FIX, "interop"))):
    if name.endswith(".mcap"):
        data = open(os.path.join(FIX, "interop", name), "rb").read()
        put("mcap_read", data)
        put("mcap_rewrite", data)
conf = os.path.join(FIX, "conformance")
small = []
for dirpath, _, files in os.walk(conf):
    for f in files:
        if f.endswith(".mcap"):
            small.append(os.path.join(dirpath, f))
for path in sorted(small)[:: max(1, len(small) // 24)]:
    data = open(path, "rb").read()
    if len(data) < 4096:
        put("mcap_read", data)

# --- ROS 1 bags
for name in ["depth_none.bag", "depth_bz2.bag", "depth_lz4.bag"]:
    put("bag_ros1", open(os.path.join(FIX, "bags", name), "rb").read())

# --- ROS 2 bag folders: metadata.yaml (storage renamed bag_0.<ext>) + the storage file
for bag in ["ros2_db3_defs", "ros2_db3_nodefs", "ros2_mcap", "ros2_zstd_file", "ros2_zstd_message"]:
    folder = os.path.join(FIX, "bags", bag)
    yaml = open(os.path.join(folder, "metadata.yaml")).read()
    storage = [f for f in os.listdir(folder) if f != "metadata.yaml"][0]
    ext = storage[storage.index("."):]
    yaml = yaml.replace(storage, "bag_0" + ext)
    data = open(os.path.join(folder, storage), "rb").read()
    y = yaml.encode()
    put("bag_ros2", struct.pack("<I", len(y)) + y + data)
