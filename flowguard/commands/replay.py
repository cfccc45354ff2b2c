"""``flowguard replay LOG``: summary tables of a decision log.

A log whose last line a crash cut off is read (the partial line is skipped with
a note); a binary file, a malformed line or a record without the needed fields
exits 2 with one line.
"""

from __future__ import annotations


def add_parser(sub) -> None:
    p = sub.add_parser("replay", help="summarise a JSON-lines decision log")
    p.add_argument("log", help="decisions.jsonl written by the Gate")
    p.set_defaults(func=run)


def run(args) -> int:
    import sys
    import warnings

    from ..decision_log import read_log, summarize

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        records = read_log(args.log)
    for w in caught:
        print(f"note: {w.message}", file=sys.stderr)
    counts, latency = summarize(records)
    print(counts.to_string())
    print()
    print("latency per stage (ms)")
    print(latency.to_string())
    return 0
