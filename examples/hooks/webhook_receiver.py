#!/usr/bin/env python3
"""A tiny webhook receiver for robotd's ``[hook] url`` (for trying it out locally).

python3 examples/hooks/webhook_receiver.py 9009
# in the robot's TOML:  [hook]  url = "http://127.0.0.1:9009/tasks"
"""

import json
import sys
from http.server import BaseHTTPRequestHandler, HTTPServer


class Handler(BaseHTTPRequestHandler):
    def do_POST(self) -> None:
        event = json.loads(self.rfile.read(int(self.headers["content-length"])))
        print(
            f"{event['robot']}: {event['status']}, tasks {[t['id'] for t in event['tasks']]}",
            flush=True,
        )
        self.send_response(204)
        self.end_headers()


HTTPServer(("127.0.0.1", int(sys.argv[1]) if len(sys.argv) > 1 else 9009), Handler).serve_forever()
