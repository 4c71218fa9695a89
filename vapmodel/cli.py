"""The `vapmodel` program: subcommand wiring only; each command lives in vapmodel/commands/."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from vapdata.cliutil import Command, run_cli

COMMANDS = (
    Command("train", "vapmodel.commands.train", "Train MM-VAP on vapdata shards (one split or fold)."),
    Command("evaluate", "vapmodel.commands.evaluate", "Score turn-taking events of a trained model on a split."),
    Command("cache", "vapmodel.commands.cache", "Cache the frozen frontend's features of built shards (faster training)."),
    Command("cv", "vapmodel.commands.cv", "k-fold cross-validation: train and evaluate every fold, mean ± std tables."),
    Command("plot", "vapmodel.commands.plot", "Plot VA, p_now and p_future of one session with its events."),
    Command("report", "vapmodel.commands.report", "The paper's tables (I, II, IV) from cv outputs, markdown or LaTeX."),
    Command("predict", "vapmodel.commands.predict", "Per-frame predictions of a run on a recording, manifest or built session."),
    Command("serve", "vapmodel.commands.serve", "Stream a run live over WebSocket (40 ms frames in, JSON out)."),
    Command("export", "vapmodel.commands.export", "Export a run: ONNX inference engine (fp32/int8) or model folder (hf)."),
)

DESCRIPTION = (
    "Train and evaluate Multimodal Voice Activity Projection models. "
    "Typical use: `vapmodel train --shards shards/`."
)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `vapmodel` console script."""
    return run_cli("vapmodel", DESCRIPTION, COMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())
