"""rmw_zenoh's formats (protocol/ros2/rmw_zenoh.py) against golden strings from
rmw_zenoh itself, ROS 2 Jazzy release rmw_zenoh_cpp 0.2.10 (tag ``upstream/0.2.10`` of
ros2-gbp/rmw_zenoh-release; the same lines are in Kilted's 0.6.7):

- ``docs/design.md`` lines 144 and 150: the data key expressions of ``chatter``;
- ``docs/design.md`` lines 218, 224, 230: node, subscription and publisher tokens of
  demo_nodes_cpp's listener and talker;
- ``docs/design.md`` lines 352-356: the 33-byte attachment;
- ``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp`` lines 122-131: the admin space and
  entity strings; lines 489-493: the GID is XXH3-128 of the token, low word first;
- ``rmw_zenoh_cpp/src/detail/qos.cpp`` line 27: the default depth 42 (left empty).
"""

from __future__ import annotations

import struct

import pytest
import xxhash
from hypothesis import given
from hypothesis import strategies as st
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from zenoh.ext import Int64, z_serialize

from protocol.errors import DecodeError, EncodeError
from protocol.ros2 import cdr
from protocol.ros2.rmw_zenoh import (
    ADMIN_SPACE,
    RMW_ZENOH_DEFAULT_QOS,
    Attachment,
    EntityKind,
    Token,
    decode_attachment,
    encode_attachment,
    fully_qualified_name,
    gid_of,
    node_name_for,
    node_token,
    parse_qos_string,
    parse_token,
    qos,
    qos_string,
    topic_key,
)

STRING = "std_msgs/msg/String"
HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
# docs/design.md line 144 and 150 (rmw_zenoh_cpp 0.2.10)
KEY_CHATTER = f"0/chatter/std_msgs::msg::dds_::String_/{HASH}"
KEY_ROBOT1 = f"0/robot1/chatter/std_msgs::msg::dds_::String_/{HASH}"
# docs/design.md lines 218, 224, 230
NODE_LISTENER = "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
SUB_LISTENER = ("@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
                f"std_msgs::msg::dds_::String_/{HASH}/::,10:,:,:,,")
PUB_TALKER = ("@ros2_lv/0/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
              f"std_msgs::msg::dds_::String_/{HASH}/::,7:,:,:,,")


def test_type_name_and_hash_of_std_msgs_string_are_rmw_zenohs() -> None:
    assert cdr.dds_type_name(STRING) == "std_msgs::msg::dds_::String_"
    assert cdr.type_hash(STRING) == HASH


def test_data_keys_match_the_design_document() -> None:
    args = (cdr.dds_type_name(STRING), cdr.type_hash(STRING))
    assert topic_key(0, fully_qualified_name("chatter"), *args) == KEY_CHATTER
    assert topic_key(0, fully_qualified_name("chatter", "/robot1"), *args) == KEY_ROBOT1
    assert topic_key(7, "/natnav/pose", "t", "h") == "7/natnav/pose/t/h"


def test_node_token_matches_the_design_document() -> None:
    tok = node_token(0, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "/", "listener")
    assert tok.key == NODE_LISTENER
    assert tok.key.startswith(ADMIN_SPACE + "/") and "/NN/" in tok.key


@pytest.mark.parametrize(("golden", "zid", "kind", "node", "depth"), [
    (SUB_LISTENER, "aac3178e146ba6f1fc6e6a4085e77f21", EntityKind.SUBSCRIPTION, "listener", 10),
    (PUB_TALKER, "8b20917502ee955ac4476e0266340d5c", EntityKind.PUBLISHER, "talker", 7),
])
def test_entity_tokens_match_the_design_document(golden: str, zid: str, kind: EntityKind,
                                                 node: str, depth: int) -> None:
    tok = Token(0, zid, 0, 10, kind, "/", node, topic="/chatter",
                dds_type=cdr.dds_type_name(STRING), type_hash=cdr.type_hash(STRING),
                qos=qos(depth))
    assert tok.key == golden
    back = parse_token(golden)
    assert back == tok and back.kind is kind and back.qos == qos(depth)


def test_namespaced_tokens_mangle_every_slash() -> None:
    tok = Token(3, "ab", 0, 4, EntityKind.PUBLISHER, "/natnav", "localizer",
                topic=fully_qualified_name("pose", "/natnav"), dds_type="t", type_hash="h",
                qos=qos(10))
    assert tok.key == "@ros2_lv/3/ab/0/4/MP/%/%natnav/localizer/%natnav%pose/t/h/::,10:,:,:,,"
    assert parse_token(tok.key) == tok


def test_default_qos_is_rmw_zenohs_and_leaves_every_chunk_empty() -> None:
    assert RMW_ZENOH_DEFAULT_QOS.depth == 42  # qos.cpp line 27
    assert qos_string(RMW_ZENOH_DEFAULT_QOS) == "::,:,:,:,,"
    assert qos_string(qos(10)) == "::,10:,:,:,,"
    # non-default values are their rmw/types.h numbers
    assert qos_string(qos(5, reliable=False)) == "2::,5:,:,:,,"
    assert qos_string(qos(1, transient_local=True)) == ":1:,1:,:,:,,"
    keep_all = Qos(QosHistory.KEEP_ALL, 42, QosReliability.RELIABLE, QosDurability.VOLATILE,
                   QosTime(1, 500), QosTime(0, 0), QosLiveliness.MANUAL_BY_TOPIC,
                   QosTime(2, 0), False)
    assert qos_string(keep_all) == "::2,:1,500:0,0:3,2,0"


_time = st.builds(QosTime, st.integers(0, 2**33), st.integers(0, 999_999_999))
_qos = st.builds(Qos, st.sampled_from([QosHistory.KEEP_LAST, QosHistory.KEEP_ALL]),
                 st.integers(0, 10_000), st.sampled_from([QosReliability.RELIABLE,
                                                          QosReliability.BEST_EFFORT]),
                 st.sampled_from([QosDurability.VOLATILE, QosDurability.TRANSIENT_LOCAL]),
                 _time, _time, st.sampled_from([QosLiveliness.AUTOMATIC,
                                                QosLiveliness.MANUAL_BY_TOPIC]),
                 _time, st.just(False))


@given(_qos)
def test_qos_string_round_trips(q: Qos) -> None:
    assert parse_qos_string(qos_string(q)) == q


def test_bad_tokens_and_qos_strings_are_decode_errors() -> None:
    for bad in ("natnav/ute1/pose", "@ros2_lv/0/z/0/0/XX/%/%/n", "@ros2_lv/0/z/0/0/NN/%/%",
                "@ros2_lv/x/z/0/0/NN/%/%/n", NODE_LISTENER + "/extra",
                PUB_TALKER.rsplit("/", 1)[0]):
        with pytest.raises(DecodeError):
            parse_token(bad)
    for bad in ("", "::", "::,10:,:,:,", "a::,10:,:,:,,", "::,10:,:,:,,:"):
        with pytest.raises(DecodeError):
            parse_qos_string(bad)
    with pytest.raises(EncodeError):
        _ = Token(0, "z", 0, 1, EntityKind.PUBLISHER, "/", "n").key  # no topic


def test_gid_is_xxh3_128_of_the_token_low_word_first() -> None:
    # XXH3-128 of the empty input, the reference implementation's known answer
    assert gid_of("") == bytes.fromhex("7f498d4624c30160d8984701d306aa99")
    h = xxhash.xxh3_128_intdigest(PUB_TALKER.encode())
    g = parse_token(PUB_TALKER).gid
    assert struct.unpack("<QQ", g) == (h & (2**64 - 1), h >> 64)


def test_attachment_is_zenoh_ext_serialization_of_two_int64_and_the_gid() -> None:
    gid = gid_of(PUB_TALKER)
    a = Attachment(42, 1_765_000_000_123_456_789, gid)
    data = encode_attachment(a)
    # design.md: 8 bytes seq LE, 8 bytes timestamp LE, 1 byte GID length (16), 16 bytes
    assert len(data) == 33 and data[16] == 16
    assert data[:8] == (42).to_bytes(8, "little") and data[17:] == gid
    # the serializer rmw_zenoh uses (zenoh::ext::Serializer), from zenoh's own Python side
    ref = z_serialize((Int64(42), Int64(1_765_000_000_123_456_789), gid)).to_bytes()
    assert data == ref
    assert decode_attachment(data) == a
    with pytest.raises(DecodeError):
        decode_attachment(data[:-1])
    with pytest.raises(DecodeError):
        decode_attachment(data[:16] + b"\x0f" + data[17:])
    with pytest.raises(EncodeError):
        encode_attachment(Attachment(1, 2, b"short"))


def test_names_follow_ros2_rules() -> None:
    assert fully_qualified_name("pose", "/natnav") == "/natnav/pose"
    assert fully_qualified_name("/tf", "/natnav") == "/tf"
    assert fully_qualified_name("scan", "/") == "/scan"
    for bad in ("9pose", "po-se", ""):
        with pytest.raises(ValueError):
            fully_qualified_name(bad, "/natnav")
    assert node_name_for("hb-b.1") == "hb_b_1" and node_name_for("1x") == "_1x"
