"""``flowguard replay LOG``: summary tables of a decision log."""

from __future__ import annotations


def add_parser(sub) -> None:
    p = sub.add_parser("replay", help="summarise a JSON-lines decision log")
    p.add_argument("log", help="decisions.jsonl written by the Gate")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..decision_log import read_log, summarize

    counts, latency = summarize(read_log(args.log))
    print(counts.to_string())
    print()
    print("latency per stage (ms)")
    print(latency.to_string())
    return 0
