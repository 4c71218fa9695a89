"""A trained run as a self-contained model folder with a model card (`vapmodel export --format hf`).

A model folder holds what using the model needs, and nothing of its training::

    DIR/model.safetensors   the run's best (or last) weights, byte for byte
    DIR/config.yaml         the resolved config (rebuilds the model)
    DIR/build_config.json   the build's face detector, crop preset and face look-ahead (live face tracking)
    DIR/model.json          provenance: the run it came from, which weights, run.json, the live settings
    DIR/eval_*.json         the run's evaluation reports (tuned event thresholds, metrics)
    DIR/README.md           the model card (Hugging Face format: metadata + text)

:func:`vapmodel.runs.load_run` loads it like a run directory, so
``StreamingPredictor.from_run(DIR)``, ``vapmodel predict --checkpoint DIR`` and
``vapmodel serve --checkpoint DIR`` need nothing else. Every finished `vapmodel train`
run gets the same card (:func:`write_model_card`, ``RUN/README.md``).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import yaml

from vapdata.build.config import BuildConfig, BuildConfigFile
from vapdata.constants import BUILD_CONFIG_NAME, FRAME_HZ, SAMPLE_RATE
from vapdata.fsutil import atomic_write_bytes
from vapdata.index import read_index
from vapmodel.backbone_names import CAUSAL_TRAINING, training_setting
from vapmodel.runs import (
    CONFIG_FILE,
    MODEL_INFO,
    MODEL_WEIGHTS,
    LiveSettings,
    ModelFolderInfo,
    RunError,
    RunInfo,
    is_model_folder,
    load_run,
    read_model_folder_info,
    read_run_info,
    run_build_config,
    tool_versions,
    write_json_file,
)

log = logging.getLogger(__name__)

CARD_FILE = "README.md"
EVAL_GLOB = "eval_*.json"
AV_HUBERT_BACKBONES = ("whisper_flamingo",)  # backbones whose pretrained weights are AV-HuBERT's
AV_HUBERT_LICENCE = {
    "license": "other",
    "license_name": "av-hubert-license",
    "license_link": "https://github.com/facebookresearch/av_hubert/blob/main/LICENSE",
}
EVENT_NAMES = {
    "shift_hold": "shift vs hold", "short_long": "short vs long", "shift_prediction": "shift prediction",
    "backchannel_prediction": "backchannel prediction",
}  # fmt: skip
CARD_METRICS = ("balanced_accuracy", "f1")


def write_model_folder(run_dir: Path, out_dir: Path, weights: str = "best") -> Path:
    """Write the model folder of a finished run (``weights``: best or last) to ``out_dir``.

    The weights are checked against the config first (a folder that would not load is not
    written); ``out_dir`` may be new, empty, or an earlier model folder (then replaced file by file).
    """
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    if is_model_folder(run_dir):
        raise RunError(f"{run_dir} is already a model folder: export from the run directory it came from")
    if out_dir.exists() and any(out_dir.iterdir()) and not is_model_folder(out_dir):
        raise RunError(f"{out_dir} exists and is not a model folder: give a new or empty --out")
    _, _, info = load_run(run_dir, weights)  # RunError naming the file if the weights do not fit the config
    build_config = run_build_config(run_dir, info)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out_dir / MODEL_WEIGHTS, (run_dir / f"{weights}.safetensors").read_bytes())
    atomic_write_bytes(out_dir / CONFIG_FILE, (run_dir / CONFIG_FILE).read_bytes())
    if build_config is not None:
        write_json_file(out_dir / BUILD_CONFIG_NAME, BuildConfigFile(build_config).to_dict())
    else:
        (out_dir / BUILD_CONFIG_NAME).unlink(missing_ok=True)  # an earlier export's is not this run's
        log.warning("%s has no build config (nor its shards): the model folder cannot track faces "
                    "in camera video; copy the shards' %s into %s", run_dir, BUILD_CONFIG_NAME, out_dir)  # fmt: skip
    for old in out_dir.glob(EVAL_GLOB):  # an earlier export's reports are not this run's
        old.unlink()
    for report in sorted(run_dir.glob(EVAL_GLOB)):
        atomic_write_bytes(out_dir / report.name, report.read_bytes())
    model_info = ModelFolderInfo(weights, str(run_dir.resolve()), time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                 tool_versions(), live_settings(build_config), info)  # fmt: skip
    write_json_file(out_dir / MODEL_INFO, model_info.to_dict())
    write_model_card(out_dir)
    return out_dir


def live_settings(build: BuildConfig | None) -> LiveSettings:
    """What live use must match: rates, and the build's face detector, crop preset and look-ahead."""
    if build is None:
        return LiveSettings(FRAME_HZ, SAMPLE_RATE, None, {}, None, None)
    return LiveSettings(FRAME_HZ, SAMPLE_RATE, build.detector, dict(build.detector_options), build.crop, build.face_lookahead)


# --- the card ----------------------------------------------------------------------------


def write_model_card(folder: Path) -> Path:
    """README.md of a run directory or model folder, from its config, provenance and eval_*.json."""
    from huggingface_hub import ModelCard

    folder = Path(folder)
    facts = card_facts(folder)
    card = ModelCard(f"---\n{card_data(facts).to_yaml()}\n---\n\n{card_text(facts)}")
    path = folder / CARD_FILE
    atomic_write_bytes(path, str(card).encode())
    return path


def card_facts(folder: Path) -> dict[str, Any]:
    """Everything the card says, read from the folder's files."""
    config = yaml.safe_load((folder / CONFIG_FILE).read_text())
    model_folder = is_model_folder(folder)
    if model_folder:
        model_info = read_model_folder_info(folder)
        info, live = model_info.run, model_info.live
    else:
        info = read_run_info(folder)
        live = live_settings(run_build_config(folder, info))
    sessions = [s for part in info.sessions.values() for s in part]
    return {
        "name": folder.resolve().name, "config": config, "info": info, "live": live,
        "backbone": config["backbone"]["name"], "causal": bool(config["model"].get("causal", True)),
        "training": training_setting((config["backbone"].get("options") or {}).get("batchnorm")),
        "corpora": sorted({s.split("/")[0] for s in sessions}), "languages": training_languages(info, sessions),
        "reports": [(path.name, json.loads(path.read_text())) for path in sorted(folder.glob(EVAL_GLOB))],
        "model_folder": model_folder,
    }  # fmt: skip


def training_languages(info: RunInfo, sessions: list[str]) -> list[str]:
    """Languages of the training sessions, from the shards' index when it is still there."""
    try:
        entries = read_index(info.shards) if info.shards else []
    except (FileNotFoundError, ValueError):
        return []
    wanted = set(sessions)
    return sorted({e.language for e in entries if e.id in wanted and e.language})


def card_data(facts: dict[str, Any]):
    """The card's metadata: licence, backbone, datasets, tags and the model-index of the evaluations."""
    from huggingface_hub import ModelCardData

    backbone = facts["backbone"]
    licence = AV_HUBERT_LICENCE if backbone in AV_HUBERT_BACKBONES else {"license": "mit"}
    tags = ["turn-taking", "voice-activity-projection", "audio-visual", "dialogue", "mmvap", backbone,
            "causal" if facts["causal"] else "non-causal"]  # fmt: skip
    if backbone in AV_HUBERT_BACKBONES:
        tags.append("non-commercial")
    return ModelCardData(
        model_name=facts["name"], library_name="mmvap", tags=tags, datasets=facts["corpora"] or None,
        language=facts["languages"] or None, eval_results=eval_results(facts) or None, backbone=backbone, **licence,
    )  # fmt: skip


def eval_results(facts: dict[str, Any]) -> list:
    """One model-index result per evaluation report, event type and metric (at the tuned threshold if tuned)."""
    from huggingface_hub import EvalResult

    results = []
    for name, report in facts["reports"]:
        meta = report.get("meta", {})
        corpora = sorted({s.split("/")[0] for s in meta.get("sessions", [])}) or ["unknown"]
        for event, label in EVENT_NAMES.items():
            scores, threshold = event_scores(report, event)
            for metric in CARD_METRICS if scores else ():
                results.append(EvalResult(
                    task_type="voice-activity-projection", task_name=f"turn-taking: {label}",
                    dataset_type="+".join(corpora), dataset_name=f"{'+'.join(corpora)} {meta.get('split', '?')} split",
                    dataset_split=str(meta.get("split")), dataset_config=f"fold {meta.get('fold')}",
                    metric_type=metric, metric_value=round(float(scores[metric]), 4),
                    metric_name=f"{label} {metric.replace('_', ' ')} (threshold {threshold:g})",
                    dataset_args={"report": name},
                ))  # fmt: skip
    return results


def event_scores(report: dict[str, Any], event: str) -> tuple[dict[str, Any] | None, float]:
    """An event's scores in a report: at its tuned threshold when there is one, else at 0.5."""
    entry = report.get(event)
    if not isinstance(entry, dict):
        return None, 0.5
    tuned = entry.get("tuned")
    if isinstance(tuned, dict):
        return tuned, float(tuned.get("threshold", 0.5))
    return entry, float(entry.get("threshold", 0.5))


def card_text(facts: dict[str, Any]) -> str:
    """The card's text: what the model is, intended use, limits, how to run it, data, results, licence."""
    config, live, info = facts["config"], facts["live"], facts["info"]
    model, data = config["model"], config["data"]
    target = "DIR" if facts["model_folder"] else "RUN"
    non_commercial = facts["backbone"] in AV_HUBERT_BACKBONES
    lines = [
        f"# {facts['name']}: MM-VAP turn-taking model",
        "",
        f"Multimodal Voice Activity Projection: from both speakers' audio and face crops, predicts "
        f"who will hold the floor in the next 0.6 s (`p_now`) and 0.6-2 s (`p_future`) and each "
        f"speaker's voice activity, every {1000 // FRAME_HZ} ms. Backbone `{facts['backbone']}`, "
        f"modality `{model.get('modality', 'av')}`, {'causal (no output uses later input)' if facts['causal'] else 'NON-causal (looks ahead; not for live use)'}, "
        f"context limit {model.get('context_limit_s')} s, fine-tuning `{model.get('finetune')}`"
        + ("." if facts["training"] == CAUSAL_TRAINING else f"; {facts['training']}."),
        "",
        "## Intended use",
        "",
        "- Research on turn-taking in dyadic conversation: predicting shifts, holds and backchannel "
        "opportunities for social robots and spoken dialogue systems, live or on recordings.",
        "- Annotating recordings with predicted turn-taking moments for inspection in NOVA, ELAN or Praat.",
        "",
        "## Limits",
        "",
        "- Two speakers, one audio channel and one face camera each; 16 kHz audio, 25 fps video.",
        "- Trained on the corpora and languages listed below; other languages, settings "
        "(group talk, far-field audio, side views) and populations are untested.",
        f"- Faces must be cropped as the training data were: detector `{live.detector}`, crop preset "
        f"`{live.crop}`, face look-ahead {live.face_lookahead_frames} frames "
        "(the live tracker uses these settings; other crops change the inputs).",
        "- Predictions are probabilities, not decisions; the event thresholds (tuned on the "
        "validation split by `vapmodel evaluate`, else 0.5) may not transfer to other data.",
        "- Not for surveillance, biometric identification or decisions about people.",
        "",
        "## How to run",
        "",
        "```bash",
        "# with the MM-VAP toolkit installed (`pip install -e .` in its repository):",
        f"vapmodel predict --checkpoint {target} --audio A.wav B.wav --video A.mp4 B.mp4 --out pred.parquet \\",
        "    --events moments.json --annotations annotations/",
        f"vapmodel serve --checkpoint {target}   # live: 40 ms frames over WebSocket",
        "```",
        "",
        "```python",
        "from vapmodel.stream import StreamingPredictor",
        f'sp = StreamingPredictor.from_run("{target}")',
        "out = sp.step_frames(audio, (camera_a, camera_b))  # audio (2, 640) float32; out.p_now, out.p_future, out.va",
        "```",
        "",
        "## Training data",
        "",
        f"- Corpora: {', '.join(facts['corpora']) or 'unknown'}; languages: {', '.join(facts['languages']) or 'not recorded'}.",
        f"- Sessions: {len(info.sessions.get('train', []))} train, {len(info.sessions.get('val', []))} "
        f"validation (fold {info.fold}); {info.train_windows} training windows of {data.get('context_s')} s.",
        "- NoXi and NoXi+J are licensed under their owners' EULA: check that it allows sharing "
        "a model trained on them before you publish these weights.",
        "",
        "## Evaluation",
        "",
        *evaluation_lines(facts),
        "",
        "## Licence",
        "",
        ("**Non-commercial research use only.** The backbone contains AV-HuBERT weights, whose licence "
         "(AV-HuBERT License) forbids commercial, surveillance and biometric use and covers any model "
         "containing them; redistribute it only with that licence text and its attribution."
         if non_commercial else
         "The toolkit and the backbone's pretrained weights are MIT or BSD licensed; the training "
         "corpora's EULA may still restrict the use of these weights."),
        "",
    ]  # fmt: skip
    return "\n".join(lines)


def evaluation_lines(facts: dict[str, Any]) -> list[str]:
    """A Markdown table of each report's event scores, or how to make one."""
    if not facts["reports"]:
        target = "DIR" if facts["model_folder"] else "RUN"
        return [f"Not evaluated yet: `vapmodel evaluate --checkpoint {target} --shards SHARDS` writes eval_test.json."]
    lines = ["| report | event | balanced accuracy | F1 | threshold | support |", "| --- | --- | --- | --- | --- | --- |"]
    for name, report in facts["reports"]:
        for event, label in EVENT_NAMES.items():
            scores, threshold = event_scores(report, event)
            if scores:
                lines.append(f"| {name} | {label} | {scores['balanced_accuracy']:.3f} | {scores['f1']:.3f} | "
                             f"{threshold:g} | {scores.get('support', '')} |")  # fmt: skip
    return lines
