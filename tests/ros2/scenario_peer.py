"""Inside a network namespace: our DDS node, a cyclonedds TF publisher, the rclpy peer.

Run by ``test_ros2_node.py`` as ``python scenario_peer.py CONFIG.json`` with the project's
Python; it writes ``out`` (JSON) with what the node counted and what a cyclonedds stats
subscriber received, while the peer writes its own result file.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from cyclonedds.idl import IdlStruct

from rolling_bonxai.adapters.ros2 import idl
from rolling_bonxai.adapters.ros2.node import RollingBonxaiNode
from rolling_bonxai.adapters.ros2.wire import (
    COMMAND_QOS,
    TF_QOS,
    TF_STATIC_QOS,
    dds_qos,
    service_topics,
    topic_name,
)
from rolling_bonxai.pipeline.outputs import (
    TOPIC_CHUNK_STATS,
    TOPIC_CLEAN_MEMORY,
    TOPIC_QOS,
    TOPIC_QUICK_STATS,
    TOPIC_TRANSITION_STATE,
)
from tests.ros2.scene import scene_clouds, scene_params, tf_messages

log = logging.getLogger("scenario")


def _wait(condition: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.02)
    return condition()


def _fields(sample: Any) -> dict[str, Any]:
    return {k: v for k, v in vars(sample).items() if k not in ("header", "sample_info")}


def _call_clean_memory_service(side: Any) -> dict[str, Any] | None:
    """Call ``/rolling_bonxai/clean_memory`` as a bare DDS client; the reply or None."""
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    request_topic, reply_topic = service_topics(TOPIC_CLEAN_MEMORY)
    qos = dds_qos(COMMAND_QOS)
    requests = DataWriter(side, Topic(side, request_topic, idl.Trigger_Request), qos=qos)
    replies = DataReader(side, Topic(side, reply_topic, idl.Trigger_Response), qos=qos)
    if not _wait(lambda: bool(requests.get_matched_subscriptions()), 10.0):
        return None
    if not _wait(lambda: bool(replies.get_matched_publications()), 10.0):
        return None
    requests.write(idl.Trigger_Request())
    got: list[Any] = []

    def replied() -> bool:
        got.extend(s for s in replies.take(N=10) if isinstance(s, IdlStruct))
        return bool(got)

    if not _wait(replied, 10.0):
        return None
    return {"success": bool(got[0].success), "message": str(got[0].message)}


def main() -> None:
    logging.basicConfig(
        level=logging.INFO, stream=sys.stderr, format="%(relativeCreated)6d %(name)s %(message)s"
    )
    config = json.loads(Path(sys.argv[1]).read_text())
    work = Path(config["workdir"])
    n, points = int(config["n"]), int(config["points"])
    params = scene_params(Path(config["store"]) if config.get("store") else None)
    clouds = scene_clouds(n, points)
    arrays: dict[str, Any] = {f"cloud_{i}": pts for i, (pts, _) in enumerate(clouds)}
    arrays["stamps"] = np.array([s for _, s in clouds], dtype=np.int64)
    np.savez(work / "clouds.npz", **arrays)
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    domain = int(config["domain"])
    node = RollingBonxaiNode(params, domain_id=domain)
    node.start()
    side = DomainParticipant(domain)
    tf_static = DataWriter(
        side, Topic(side, topic_name("/tf_static"), idl.TFMessage), qos=dds_qos(TF_STATIC_QOS)
    )
    tf = DataWriter(side, Topic(side, topic_name("/tf"), idl.TFMessage), qos=dds_qos(TF_QOS))
    stats_readers = {
        name: DataReader(side, Topic(side, topic_name(name), cls), qos=dds_qos(TOPIC_QOS[name]))
        for name, cls in (
            (TOPIC_CHUNK_STATS, idl.ChunkStats),
            (TOPIC_QUICK_STATS, idl.QuickOccupancyStats),
            (TOPIC_TRANSITION_STATE, idl.RollingState),
        )
    }
    if not _wait(
        lambda: bool(tf.get_matched_subscriptions() and tf_static.get_matched_subscriptions()), 20.0
    ):
        raise SystemExit("the node never subscribed to /tf and /tf_static")
    static, dynamic = tf_messages(n)
    tf_static.write(static)
    for message in dynamic:
        tf.write(message)
    counters, core_counters = node.counters, node.core.counters
    if not _wait(lambda: counters.tf_messages >= 1 + len(dynamic), 20.0):
        raise SystemExit(f"TF never reached the node ({counters.tf_messages} messages)")

    peer_config = {
        "topic": params.topic_in,
        "frame_id": "lidar",
        "clouds": str(work / "clouds.npz"),
        "bad": bool(config.get("bad")),
        "clean": bool(config.get("clean")),
        "service": bool(config.get("service")),
        "out": str(work / "peer.json"),
    }
    (work / "peer_config.json").write_text(json.dumps(peer_config))
    log.info("TF delivered; starting the peer")
    peer = subprocess.Popen(
        [config["peer_python"], config["peer_script"], str(work / "peer_config.json")],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "ROS_DOMAIN_ID": str(domain)},
    )
    assert peer.stdin is not None and peer.stdout is not None
    dirty_before_clean: list[int] = []
    served_by_topic = [0]
    for line in peer.stdout:
        words = line.split()
        if words[:1] == ["done"]:
            break
        if words[:1] != ["sent"]:
            continue
        label = words[1]
        log.info("peer sent %s", label)
        if label == "bad":
            ok = _wait(lambda: core_counters.bad_clouds >= 1, 3.0)
        elif label == "service":
            ok = _wait(lambda: counters.clean_requests > served_by_topic[-1], 3.0)
        elif label == "clean":
            with node.locked():
                dirty_before_clean.append(len(node.core.map.dirty_chunks()))
            ok = _wait(lambda: counters.clean_requests >= 1, 3.0)
            time.sleep(0.2)  # let repeated topic requests in flight land before counting
            served_by_topic.append(counters.clean_requests)
        else:
            want = int(label) + 1
            ok = _wait(lambda want=want: core_counters.clouds_mapped >= want, 5.0)  # type: ignore[misc]
        peer.stdin.write("next\n" if ok else "again\n")
        peer.stdin.flush()
    log.info("peer collecting")
    peer_rc = peer.wait(timeout=60)
    log.info("peer exited with %s", peer_rc)
    with node.locked():
        dirty_after_clean = len(node.core.map.dirty_chunks())
    served_before_bare_client = counters.clean_requests
    service_reply = _call_clean_memory_service(side)
    time.sleep(0.5)
    stats = {}
    for name, reader in stats_readers.items():
        samples = [s for s in reader.take(N=1000) if isinstance(s, IdlStruct)]
        stats[name] = _fields(samples[-1]) if samples else None
    node.close()
    result = {
        "peer_rc": peer_rc,
        "core": {k: getattr(core_counters, k) for k in core_counters.__slots__},
        "node": {
            "clouds_received": counters.clouds_received,
            "samples_malformed": counters.samples_malformed,
            "tf_messages": counters.tf_messages,
            "clean_requests": counters.clean_requests,
            "clean_requests_before_bare_client": served_before_bare_client,
            "clean_requests_by_topic": served_by_topic[-1],
            "published": counters.published,
        },
        "stats": stats,
        "dirty_before_clean": dirty_before_clean,
        "dirty_after_clean": dirty_after_clean,
        "service_reply": service_reply,
    }
    Path(config["out"]).write_text(json.dumps(result, default=str))


if __name__ == "__main__":
    main()
