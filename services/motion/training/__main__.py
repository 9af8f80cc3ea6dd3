"""``python -m services.motion.training --profile deployment --stage 1`` (one command per stage)."""
from __future__ import annotations

import argparse
import logging
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--profile", default="deployment", choices=["deployment", "literature", "sentinel"])
    parser.add_argument("--stage", type=int, required=True)
    parser.add_argument("--data-dir", default=None, help="H3.6M folder (else $HRC_H36M_DIR)")
    parser.add_argument("--run-dir", type=Path, default=None)
    parser.add_argument("--fresh", action="store_true", help="ignore last.pt, start over")
    parser.add_argument("--steps", type=int, default=None, help="override (smoke tests)")
    parser.add_argument("--model-option", action="append", default=[], metavar="KEY=VALUE",
                        help="replace a model-config field for an A/B run, e.g. embed_norm=false (repeatable)")
    args = parser.parse_args()
    if any("=" not in o for o in args.model_option):
        parser.error("--model-option takes KEY=VALUE")
    options = dict(o.split("=", 1) for o in args.model_option)  # a repeated key: the last one wins
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from services.motion.training.loop import DEFAULT_RUN_DIR, run_stage

    run_stage(args.profile, args.stage, args.run_dir or DEFAULT_RUN_DIR, args.data_dir,
              args.fresh, args.steps, options)


if __name__ == "__main__":
    main()
