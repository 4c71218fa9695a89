"""The `vapdata` program: subcommand wiring only; each command lives in vapdata/commands/."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from vapdata.cliutil import Command, run_cli

COMMANDS = (
    Command("scan", "vapdata.commands.scan", "Inventory a corpus folder: sessions, languages, streams, what is missing."),
    Command("build", "vapdata.commands.build", "Build WebDataset shards (faces, audio, VA) from a corpus folder."),
    Command("splits", "vapdata.commands.splits", "Make session-level, language-stratified 80/10/10 splits and k folds."),
    Command("verify", "vapdata.commands.verify", "Re-check every shard against the index and decode every sample."),
    Command("inspect", "vapdata.commands.inspect", "Summarise shards (hours, languages, faces, VA, events) and draw a picture."),
    Command("index", "vapdata.commands.index", "Merge the partial indexes of a --part build into one session index."),
    Command("synth", "vapdata.commands.synth", "Generate a synthetic turn-taking corpus in the real NoXi on-disk layout."),
    Command("demo", "vapdata.commands.demo", "Synthesise a small corpus, scan it, build shards and make splits."),
    Command("export", "vapdata.commands.export", "Write built shards as a corpus for other toolkits (lhotse)."),
)

DESCRIPTION = (
    "Build multimodal turn-taking datasets from dyadic corpora. "
    "Typical use: `vapdata build noxi --root /data` then `vapdata splits --folds 4`."
)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `vapdata` console script."""
    return run_cli("vapdata", DESCRIPTION, COMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())
