"""Every flag of every `liv` subcommand's --help, as JSON: run against the tree before a restructure and
after it (SRC: the src/ folder to import) to check that no flag is lost.

    python benchmarks/guard/flags.py SRC > flags.json
"""

import json
import os
import re
import subprocess
import sys

src = sys.argv[1]
cmds = [["models"], ["convert"], ["similarity"], ["reward"], ["eval-reward"], ["embed"], ["relabel"], ["report"],
        ["plan"], ["bc", "train"], ["bc", "eval"], ["data", "check"], ["demos", "metaworld"], ["quickstart"],
        ["train"], []]
env = dict(os.environ, PYTHONPATH=src, COLUMNS="200")
out = {}
for c in cmds:
    r = subprocess.run([sys.executable, "-c", "import sys; from open_liv.cli import main; sys.exit(main(sys.argv[1:]))",
                        *c, "--help"], capture_output=True, text=True, env=env)
    out[" ".join(c)] = sorted(set(re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", r.stdout)))
print(json.dumps(out, indent=1))
