"""flowguard score: Stage-1 verdict for each prompt of a file, one line each.

Exit codes: 0 success (rejections included), 2 usage or input error.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

DEFAULT_CALIBRATION = Path("calibration/stage1_minilm.npz")


def add_parser(sub) -> None:
    p = sub.add_parser("score", help="score prompts with a Stage-1 calibration",
                       description=__doc__.splitlines()[0])
    p.add_argument("--calibration", type=Path, default=DEFAULT_CALIBRATION,
                   help=f"calibration file (default {DEFAULT_CALIBRATION}, relative to the current directory)")
    p.add_argument("--prompts", required=True, help="prompt file, one per line ('-' reads stdin)")
    p.add_argument("--json", action="store_true", help="one JSON object per line: prompt, score, threshold, accepted")
    p.add_argument("--encoder-path", type=Path, help="CLIP checkpoint or precomputed table, for non-MiniLM files")
    p.set_defaults(func=run)


def _encoder_key(encoder_name: str | None) -> str:
    from ..encoders import MiniLMEncoder

    if encoder_name in (None, MiniLMEncoder.name):
        return "minilm"
    return "clip" if encoder_name.startswith("clip:") else "precomputed"


def _read_prompts(source: str) -> list[str]:
    from ..encoders import read_prompt_file
    from ..errors import PromptError

    if source != "-":
        return read_prompt_file(source)
    prompts = [ln.strip() for ln in sys.stdin if ln.strip() and not ln.lstrip().startswith("#")]
    if not prompts:
        raise PromptError("stdin: no prompts (one per line expected)")
    return prompts


def run(args) -> int:
    from ..semantic import MahalanobisScorer
    from .calibrate import build_encoder

    peek = MahalanobisScorer.load(args.calibration)
    encoder = build_encoder(_encoder_key(peek.encoder_name), args.encoder_path)
    # Reload with the checks, so a file for another encoder or width fails loudly.
    scorer = MahalanobisScorer.load(args.calibration, encoder_name=encoder.name, dim=encoder.dim)
    prompts = _read_prompts(args.prompts)
    decision = scorer.decide(encoder.encode(prompts))
    for prompt, s, ok in zip(prompts, decision.score, decision.accepted):
        if args.json:
            score = float(s) if math.isfinite(s) else None
            print(json.dumps({"prompt": prompt, "score": score,
                              "threshold": decision.threshold, "accepted": bool(ok)}))
        else:
            print(f"{'ACCEPT' if ok else 'REJECT'}  d2={s:9.1f}  tau={decision.threshold:.1f}  {prompt}")
    return 0
