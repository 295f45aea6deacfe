"""Tally the cases that the bad-input tests logged (not a test module):

    FOCALSWEEP_CLI_LOG=/tmp/cases.jsonl python -m pytest tests/test_corpus.py
    python tests/cli_tally.py /tmp/cases.jsonl

In tally mode the corpus runs every case and asserts nothing, so the same command counts an older
tree's behaviour too."""

import json
import sys

rows = [json.loads(line) for line in open(sys.argv[1])]
tb = sum(r["traceback"] for r in rows)
clear = sum(not r["traceback"] and r["code"] in (2, 3) for r in rows)
wrong = sum(not r["traceback"] and r["code"] == 0 and r["expect"] == "error" for r in rows)
ok = sum(not r["traceback"] and r["code"] == 0 and r["expect"] != "error" for r in rows)
print(f"{len(rows)} cases tried: {clear} clear errors, {ok} correct results, {tb} tracebacks, "
      f"{wrong} silently wrong (exit 0 where an error was due), {len(rows) - tb - clear - wrong - ok} other")
