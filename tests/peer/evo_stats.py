"""Runs an evo command line (evo_ape / evo_rpe) and prints the statistics it saved, as JSON.

    evo_stats.py evo_ape kitti GT EST -a

The arguments are passed to the evo executable next to this interpreter; --save_results
writes evo's own result zip, whose stats.json is printed unchanged.
"""
import json
import os
import subprocess
import sys
import tempfile
import zipfile

tool, args = sys.argv[1], sys.argv[2:]
exe = os.path.join(os.path.dirname(sys.executable), tool)
with tempfile.TemporaryDirectory() as d:
    res = os.path.join(d, "res.zip")
    subprocess.run([exe, *args, "--save_results", res, "--no_warnings"], check=True,
                   stdout=subprocess.DEVNULL)
    with zipfile.ZipFile(res) as z:
        print(json.dumps(json.loads(z.read("stats.json"))))
