#!/usr/bin/env python3
"""A robot hook: robotd runs it with the change of the robot's tasks as JSON on stdin.

Configure it in the robot's TOML:

    [hook]
    command = "python3 examples/hooks/log_tasks.py /tmp/uav2-tasks.jsonl"

A real robot would hand the tasks to its mission executive here (new desires, in the
paper's words); this one appends each event to a file and prints a line.
"""

import json
import sys

event = json.load(sys.stdin)
tasks = ", ".join(t["id"] + (" (done)" if t["done"] else "") for t in event["tasks"]) or "none"
print(f"{event['robot']} on {event['chain']}: {event['status']}, tasks {tasks}")
if len(sys.argv) > 1:
    with open(sys.argv[1], "a", encoding="utf-8") as out:
        out.write(json.dumps(event) + "\n")
