"""ROS 2 topics as rmw_zenoh lays them out on zenoh (``kcfed.protocol.ros2``), without a network."""

from __future__ import annotations

import numpy as np
import pytest
import zenoh

from kcfed.protocol import ros2


def _joint_state(names: list[str], q: list[float], tau: list[float], sec: int = 5) -> object:
    t = ros2.message_types()
    stamp = t["builtin_interfaces/msg/Time"](sec=sec, nanosec=250_000_000)
    return t[ros2.JOINT_STATE](header=t["std_msgs/msg/Header"](stamp=stamp, frame_id="base"),
                               name=names, position=np.array(q), velocity=np.zeros(0),
                               effort=np.array(tau))


def test_the_key_is_domain_topic_dds_type_and_type_hash() -> None:
    key = ros2.topic_key("/joint_states")
    domain, topic, dds, hash_ = key.split("/")
    assert (domain, topic, dds) == ("0", "joint_states", "sensor_msgs::msg::dds_::JointState_")
    assert hash_.startswith("RIHS01_") and len(hash_) == len("RIHS01_") + 64
    assert ros2.topic_key("/ur/joint_states/", domain_id=7, hash_="TypeHashNotSupported") == (
        "7/ur/joint_states/sensor_msgs::msg::dds_::JointState_/TypeHashNotSupported")


@pytest.mark.parametrize("hash_", [None, "TypeHashNotSupported"])  # Iron and later; Humble
def test_the_subscription_matches_every_distribution_and_no_other_topic(hash_: str | None) -> None:
    sub = zenoh.KeyExpr(ros2.subscription_key("/joint_states"))
    assert sub.intersects(zenoh.KeyExpr(ros2.topic_key("/joint_states", hash_=hash_)))
    assert not sub.intersects(zenoh.KeyExpr(ros2.topic_key("/joint_states", domain_id=1)))
    assert not sub.intersects(zenoh.KeyExpr(ros2.topic_key("/ur/joint_states")))
    assert not sub.intersects(zenoh.KeyExpr(
        ros2.topic_key("/joint_states", "std_msgs/msg/String")))


@pytest.mark.parametrize("bad", ["", "/", "//a", "a//b", "joint_*", "a/$b"])
def test_a_bad_topic_name_is_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="not a ROS 2 topic name"):
        ros2.subscription_key(bad)


def test_cdr_round_trip_and_garbage_is_a_value_error() -> None:
    msg = _joint_state(["joint2", "joint1"], [0.5, -0.25], [3.0, 4.0])
    raw = ros2.encode(msg)
    assert raw[:2] == b"\x00\x01"  # CDR little-endian encapsulation, as rmw_zenoh sends it
    back = ros2.decode(raw)
    assert list(back.name) == ["joint2", "joint1"]
    assert back.header.stamp.sec == 5 and back.header.stamp.nanosec == 250_000_000
    np.testing.assert_array_equal(back.effort, [3.0, 4.0])
    with pytest.raises(ValueError, match="not a CDR"):
        ros2.decode(raw[: len(raw) // 2])
