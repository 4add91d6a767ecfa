"""``python -m agrinav.perception.data COMMAND ...``

  consolidate SRC [SRC ...] --out DST [--skip-bad]   VOC Stage 1 (+ a Stage-2 check), reports written to DST
  stats SPEC [SPEC ...] [--split 0.8,0.1,0.1] [--out DIR]   the spec's statistics table (text, JSON, Markdown)
  split SPEC --out DST [--fractions 0.8,0.1,0.1] [--seed 0] [--format voc|coco] [--group near-duplicates|folder]   write train/ val/ test/ folders
  synth SEED COUNT --out DST [--size 256] [--view mixed] [--format voc|coco] [--mosaic PNG]   export synthetic images
  measure --out OUT [--count 1000] [--mosaic PNG]    reproduce the numbers in docs/DATASETS.md
  check SPEC [SPEC ...] [--out DIR] [--max-distance 8] [--copies N] [--keep-empty] [--strict]   near-duplicate images within and across sets, conflicting boxes
  fit SPEC [SPEC ...] [--model bundled | --config RECIPE] [--size S] [--out DIR]   do the boxes fit the model's anchors at its input size?
"""

from __future__ import annotations

import argparse
import sys


def _synth(argv: list[str], prog: str | None = None) -> int:
    from agrinav.config import int_at_least

    from .coco import write_coco
    from .synthetic import generate, save_mosaic
    from .voc import write_voc

    prog = prog or "python -m agrinav.perception.data synth"
    ap = argparse.ArgumentParser(prog=prog,
                                 description="Render COUNT synthetic paddy images of SEED (deterministic) and "
                                             "write them as a VOC folder or COCO JSON.",
                                 epilog=f"Example: {prog} 7 500 --out /data/synth7 --mosaic /data/synth7.png; "
                                        f"train on it as voc:/data/synth7, or name synthetic:7:500 directly "
                                        f"(the same images, rendered on the fly)")
    ap.add_argument("seed", type=int, help="generator seed (image i of seed s is always the same)")
    ap.add_argument("count", type=int_at_least(1, "COUNT"), help="number of images, >= 1")
    ap.add_argument("--out", required=True, help="destination folder")
    ap.add_argument("--size", type=int_at_least(32, "--size"), default=256, help="image side, px, >= 32 (default 256)")
    ap.add_argument("--view", default="mixed", choices=("top", "oblique", "mixed"), help="camera view (default mixed)")
    ap.add_argument("--format", default="voc", choices=("voc", "coco"), help="output layout (default voc)")
    ap.add_argument("--workers", type=int_at_least(1, "--workers"), default=1, help="rendering processes (default 1)")
    ap.add_argument("--mosaic", default=None, help="also write a mosaic PNG of the first images here")
    a = ap.parse_args(argv)
    ds = generate(a.seed, a.count, a.size, view=a.view, workers=a.workers)
    if a.format == "voc":
        write_voc(ds, a.out)
    else:
        write_coco(ds, f"{a.out}/annotations.json")
    if a.mosaic:
        save_mosaic(ds, a.mosaic)
    print(f"wrote {len(ds)} images to {a.out} ({a.format})")
    return 0


PROG = "python -m agrinav.perception.data"
COMMANDS = ("consolidate", "stats", "split", "synth", "measure", "check", "fit")


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """Run one data command; ``prog`` names the command line in help and errors (``agrinav data`` when
    called through the main CLI)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    usage = __doc__.replace(PROG, prog).replace("``", "")
    if not argv or argv[0] in ("-h", "--help"):
        print(usage)
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd == "consolidate":
        from .voc import main as run
    elif cmd == "stats":
        from .stats import main as run
    elif cmd == "split":
        from .splits import main as run
    elif cmd == "measure":
        from .measure import main as run
    elif cmd == "check":
        from .check import main as run
    elif cmd == "fit":  # needs a model: the module lives beside the models, not in the data layer
        from agrinav.perception.anchor_fit import main as run
    elif cmd == "synth":
        run = _synth
    else:
        print(f"{prog}: unknown command {cmd!r}\n{usage}", file=sys.stderr)
        return 2
    from .sample import DatasetError

    try:
        return run(rest, prog=f"{prog} {cmd}")
    except DatasetError as e:
        print(f"{prog} {cmd}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
