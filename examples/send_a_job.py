"""Send a panel job to a workstation over Zenoh, as a conveyor's gateway would, and
follow its events until the panel is done.

    python examples/send_a_job.py ENDPOINT [PREFIX]    # e.g. tcp/127.0.0.1:7447 cvf/sim/ws0

The protocol is docs/protocol.md: one query per command, each answered once, ok or why not.
"""

import queue
import sys

from cvfd.bus.transport import BusClient, BusConfig

endpoint, prefix = sys.argv[1], (sys.argv[2] if len(sys.argv) > 2 else "cvf/sim/ws0")
events: "queue.Queue[dict]" = queue.Queue()

with BusClient(BusConfig(prefix=prefix, connect=[endpoint], listen=[])) as client:
    client.subscribe_events(events.put)
    status = client.latest_status(timeout_s=5.0)
    print("workstation state:", None if status is None else status["state"])

    reply = client.request(
        "panel_arrival", {"panel_id": "P7", "spec": "default", "job": "transplant", "slots": [[1, 1]]}, timeout_s=10.0
    )
    if not reply["ok"]:
        sys.exit(f"refused: {reply['error']['code']}: {reply['error']['message']}")
    print("accepted; slots", reply["slots"], "with demonstration", reply["demonstration_id"])

    while True:  # the outcome of each task as cvfd saw it, then the panel's summary
        event = events.get(timeout=180.0)
        if event["event"] == "task_result":
            print(f"slot {event['slot']}: {'succeeded' if event['succeeded'] else 'failed'} ({event['reason']})")
        elif event["event"] == "panel_done":
            print(f"panel {event['panel_id']} done ({event['ended_by']}): done {event['done']}")
            break
