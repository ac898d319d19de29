"""One typed configuration: the backend spec in EvalSettings, the options every evaluation
command shares, ``--config FILE`` and the OUT/config.toml each run folder records."""

import json
import tomllib

import pytest
import typer
from typer.testing import CliRunner

from dvvln.cli import app
from dvvln.cli.options import SHARED_OPTIONS, settings_from
from dvvln.cli.evaluate import REAL_DATA_EVAL, next_command
from dvvln.eval.config import (
    CONFIG_FILE,
    ConfigError,
    config_text,
    dumps_toml,
    read_config,
    settings_from_mapping,
    settings_mapping,
)
from dvvln.eval.backends import BackendSpec
from dvvln.eval.setup import EvalSettings
from tests.runner_helpers import rule_backend

pytestmark = pytest.mark.usefixtures("one_thread")

COMMANDS = ("eval", "ablate", "sweep", "study verifiers", "demo")
#: shared options a command leaves out, because they do not apply to it
NOT_APPLICABLE = {
    "eval": set(),
    "ablate": {"selector"},  # --modes
    "sweep": set(),
    "study verifiers": {"selector", "tfv", "mev", "candidates"},  # each row sets them
    "demo": {"data", "annotations", "dataset", "split", "limit", "selector", "model", "backend", "base_url",
             "adapter", "seed"},  # its own world and embedded model
}
#: demo's own options that share a flag with a shared one and mean something else
DEMO_OWN = {"adapter": ("world", "Adapter for the embedded model"), "seed": (0, "Seed of the world")}


def _command(path: str):
    command = typer.main.get_command(app)
    for name in path.split():
        command = command.commands[name]
    return command


def _params(path: str) -> dict:
    return {p.name: p for p in _command(path).params}


def test_the_shared_options_agree_across_commands():
    shared = {o.name for o in SHARED_OPTIONS}
    reference = _params("eval")
    assert shared <= set(reference)
    for path in COMMANDS:
        params = _params(path)
        assert {n for n in shared if n not in params} == NOT_APPLICABLE[path] - set(DEMO_OWN if path == "demo" else ())
        for name in shared - NOT_APPLICABLE[path]:
            mine, theirs = params[name], reference[name]
            assert (mine.opts, mine.secondary_opts, mine.default, mine.help, mine.is_flag) == (
                theirs.opts, theirs.secondary_opts, theirs.default, theirs.help, theirs.is_flag), (path, name)
        assert ("config" in params) is (path != "demo")
    demo = _params("demo")
    for name, (default, help_start) in DEMO_OWN.items():
        assert demo[name].default == default and demo[name].help.startswith(help_start)
    # options that had drifted apart are everywhere now
    for path in ("eval", "ablate", "sweep", "study verifiers"):
        assert {"max_new_tokens", "K", "P", "avoid_revisits", "device", "dtype"} <= set(_params(path)), path


def test_every_documented_option_name_still_works():
    flags = {f for p in _command("eval").params for f in (*p.opts, *p.secondary_opts)}
    for flag in ("--split --data --annotations --dataset --limit --selector --K --P --R --temperature "
                 "--verify-temperature --seed --batch-episodes --adapter --model --backend --base-url --threads "
                 "--autocast --captions --caption-words --entities --option-order --example --no-example "
                 "--avoid-revisits --allow-revisits --greedy-candidate --sampled-candidates --mev-salience --tfv "
                 "--mev --candidates --max-new-tokens --ray --workers --out --config").split():
        assert flag in flags, flag
    defaults = {p.name: p.default for p in _command("eval").params}
    assert (defaults["temperature"], defaults["verify_temperature"], defaults["K"], defaults["P"]) == (0.2, 1.0, 4, 4)
    assert (defaults["R"], defaults["selector"], defaults["adapter"], defaults["backend"]) == (1, "dual", "none", "hf")
    assert (defaults["caption_words"], defaults["max_new_tokens"], defaults["workers"]) == (12, 40, 2)
    assert {"modes"} <= set(_params("ablate")) and {"ks", "ps", "temperatures"} <= set(_params("sweep"))
    assert {"qualities", "selectors", "model_selectors", "memo", "per_sample"} <= set(_params("study verifiers"))
    assert {"episodes", "modes", "threads", "autocast"} <= set(_params("demo"))
    # training picks bf16 autocast only where the machine has it fast (train.config.autocast_for)
    assert _params("train")["autocast"].default == "auto"


# -- the backend spec ----------------------------------------------------------------------------

def test_the_backend_spec_is_validated_by_field():
    assert EvalSettings().backend == BackendSpec()
    assert EvalSettings(backend={"kind": "hf", "threads": 2}).backend.threads == 2
    assert BackendSpec(autocast=False).autocast == "off" and BackendSpec(adapter=None).adapter == "none"
    for kwargs, message in [({"kind": "tgi"}, "unknown backend 'tgi'"), ({"threads": 0}, "--threads must be >= 1"),
                            ({"kind": "openai"}, "needs --base-url"),
                            ({"kind": "openai", "base_url": "http://x/v1", "autocast": "on"},
                             "--autocast applies to --backend hf"),
                            ({"autocast": "maybe"}, "--autocast must be auto, on or off"),
                            ({"threads": "2"}, "backend.threads must be an integer"),
                            ({"options": {"api_key": "sk-1"}}, "secrets are never settings"),
                            ({"options": {"model": "x"}}, "set the backend's model field")]:
        with pytest.raises(ValueError, match=message):
            BackendSpec(**kwargs)
    with pytest.raises(ValueError, match="unknown key 'backend.kinds'"):
        EvalSettings(backend={"kinds": "hf"})
    with pytest.raises(ValueError, match="K must be an integer"):
        EvalSettings(K="4")
    assert BackendSpec(autocast="off", dtype="bf16", options={"batch_size": 1}).backend_kwargs() == {
        "autocast": False, "dtype": "bf16", "batch_size": 1}
    assert BackendSpec().backend_kwargs() == {}  # the backends' own defaults, untouched


# -- TOML ----------------------------------------------------------------------------------------

def test_the_toml_writer_reads_back_with_tomllib():
    mapping = {"text": 'a "quoted" \\ line\nnext\ttab \x01 é', "n": -3, "x": 0.1, "big": 1e300, "tiny": 1e-7,
               "flag": True, "none": None, "items": [1, 2.5, "three"], "nested": {"a": {"b": 1}, "c": "d"},
               "odd key": 1, "empty": {}}
    back = tomllib.loads(dumps_toml(mapping, header="two\nlines"))
    expected = {k: v for k, v in mapping.items() if k not in ("none", "empty")}
    assert back == expected
    with pytest.raises(ValueError, match="cannot write"):
        dumps_toml({"x": object()})


def test_config_toml_round_trips_to_the_same_settings():
    settings = EvalSettings(dataset="r2r", split="val_unseen", annotations="/a/b c.json", limit=3, caption_words=None,
                            selector="dual", K=3, P=2, R=2, temperature=0.35, verify_temperature=0.9, top_p=0.9,
                            max_new_tokens=17, in_context_example=False, seed=11, batch_episodes=2,
                            avoid_revisits=True, mev_salience="predicted", greedy_candidate=True,
                            option_order="straight-first", tfv="oracle:0.8", mev="model", candidates="per-sample",
                            backend=BackendSpec(kind="hf", model='dir "x"', adapter="world", threads=2,
                                                autocast="on", dtype="bf16", options={"batch_size": 4}),
                            extra={"label": "ab", "tags": ["x", "y"]})
    text = config_text(settings, data="/data/root", command="eval", command_values={"workers": 3, "ray": None})
    mapping = tomllib.loads(text)
    assert settings_from_mapping(mapping) == settings
    assert mapping["data"] == "/data/root" and mapping["eval"] == {"workers": 3}
    assert mapping["caption_words"] == 0  # whole captions, as --caption-words 0
    assert settings_from_mapping(tomllib.loads(config_text(EvalSettings()))) == EvalSettings()


def test_no_secret_is_ever_written(monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-from-the-environment")
    spec = BackendSpec(kind="openai", base_url="http://127.0.0.1:9/v1")
    spec.options["api_key"] = "sk-smuggled"  # past validation, by hand
    text = config_text(EvalSettings(backend=spec))
    assert "sk-" not in text and "api_key" not in text
    assert "backend" in settings_mapping(EvalSettings(backend=spec))


def test_unknown_keys_name_the_file_and_the_key(tmp_path):
    path = tmp_path / "run.toml"
    for text, key in [("K = 2\nbogus = 1\n", "'bogus'"), ("[backend]\nkind = 'hf'\nmodels = 'x'\n", "'backend.models'"),
                      ("[eval]\nworkerz = 2\n", "'eval.workerz'"), ("[backend]\napi_key = 'sk-1'\n", "'backend.api_key'")]:
        path.write_text(text)
        with pytest.raises(ConfigError) as error:
            read_config(path, "eval", ["ray", "workers"])
        assert str(path) in str(error.value) and key in str(error.value)
    path.write_text("K = 'four'\n")
    with pytest.raises(ConfigError, match="K must be an integer"):
        read_config(path, "eval")
    path.write_text("K = [\n")
    with pytest.raises(ConfigError, match="not a readable TOML file"):
        read_config(path, "eval")
    path.write_text("K = 2\n[ablate]\nmodes = 'greedy'\n[sweep]\nanything = 1\n")  # other commands' tables are theirs
    assert read_config(path, "ablate", ["modes"]).command == {"modes": "greedy"}
    assert read_config(path, "eval", ["ray", "workers"]).settings == {"K": 2}


# -- the commands --------------------------------------------------------------------------------

@pytest.fixture
def scripted(monkeypatch):
    """The commands' backend is the rule backend; every spec they build is kept."""
    specs = []

    def build(spec):
        specs.append(spec)
        return rule_backend()

    monkeypatch.setattr("dvvln.eval.backends.build_backend", build)
    return specs


def _records(run_dir):
    """results.jsonl without the measured wall-clock cost."""
    records = [json.loads(line) for line in (run_dir / "results.jsonl").read_text().splitlines()]
    for record in records:
        record["cost"].pop("wall_seconds")
    return records


def test_a_config_file_sets_values_and_given_flags_override_them(line_world, tmp_path, scripted):
    config = tmp_path / "my.toml"
    config.write_text(f'data = "{line_world}"\nselector = "vote"\nK = 2\nP = 1\nseed = 5\nlimit = 1\n'
                      '[backend]\nmodel = "from-the-file"\nthreads = 1\n[eval]\nworkers = 3\n')
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["eval", "--config", str(config), "--out", str(out), "--seed", "7", "--P", "2",
                                      "--K", "4"])  # --K 4 is the default, given: it still overrides
    assert result.exit_code == 0, result.output
    recorded = tomllib.loads((out / CONFIG_FILE).read_text())
    assert (recorded["selector"], recorded["K"], recorded["P"], recorded["seed"], recorded["limit"]) == ("vote", 4, 2, 7, 1)
    assert recorded["backend"]["model"] == "from-the-file" and recorded["eval"] == {"workers": 3}
    assert recorded["data"] == str(line_world)
    assert scripted == [BackendSpec(model="from-the-file", threads=1)]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["config"]["K"] == 4 and metrics["config"]["backend"]["model"] == "from-the-file"
    assert metrics["episodes"] == 1


def test_the_recorded_config_reproduces_an_eval_run(line_world, tiny_llama, tmp_path):
    out, again = tmp_path / "run", tmp_path / "again"
    args = ["eval", "--data", str(line_world), "--model", str(tiny_llama), "--out", str(out), "--selector", "dual",
            "--K", "2", "--P", "2", "--limit", "1", "--max-new-tokens", "6", "--seed", "3", "--threads", "1",
            "--autocast", "off", "--caption-words", "0"]
    assert (result := CliRunner().invoke(app, args)).exit_code == 0, result.output
    result = CliRunner().invoke(app, ["eval", "--config", str(out / CONFIG_FILE), "--out", str(again)])
    assert result.exit_code == 0, result.output
    assert _records(again) == _records(out)
    assert (again / "submission.json").read_text() == (out / "submission.json").read_text()
    assert (again / CONFIG_FILE).read_text() == (out / CONFIG_FILE).read_text()
    assert tomllib.loads((out / CONFIG_FILE).read_text())["caption_words"] == 0


def test_ablate_sweep_and_study_record_every_run_folder(line_world, tmp_path, scripted):
    common = ["--data", str(line_world), "--K", "2", "--P", "1", "--limit", "1"]
    out = tmp_path / "abl"
    result = CliRunner().invoke(app, ["ablate", *common, "--modes", "greedy,vote", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert tomllib.loads((out / CONFIG_FILE).read_text())["ablate"] == {"modes": "greedy,vote"}
    assert tomllib.loads((out / "vote" / CONFIG_FILE).read_text())["selector"] == "vote"
    again = tmp_path / "vote-again"
    assert CliRunner().invoke(app, ["eval", "--config", str(out / "vote" / CONFIG_FILE), "--out", str(again)]).exit_code == 0
    assert _records(again) == _records(out / "vote")
    redo = tmp_path / "abl-again"
    assert CliRunner().invoke(app, ["ablate", "--config", str(out / CONFIG_FILE), "--out", str(redo)]).exit_code == 0
    assert _records(redo / "greedy") == _records(out / "greedy")

    out = tmp_path / "sweep"
    result = CliRunner().invoke(app, ["sweep", *common, "--selector", "vote", "--Ks", "1,3", "--Ps", "", "--out", str(out)])
    assert result.exit_code == 0, result.output
    points = {name: tomllib.loads((out / name / CONFIG_FILE).read_text()) for name in ("K1", "K3")}
    assert [(p["K"], p["P"], p["selector"]) for p in points.values()] == [(1, 1, "vote"), (3, 1, "vote")]
    assert tomllib.loads((out / CONFIG_FILE).read_text())["sweep"]["ks"] == "1,3"

    out = tmp_path / "study"
    result = CliRunner().invoke(app, ["study", "verifiers", *common, "--qualities", "1.0", "--selectors", "dual",
                                      "--model-selectors", "", "--out", str(out)])
    assert result.exit_code == 0, result.output
    row = tomllib.loads((out / "dual-oracle1" / CONFIG_FILE).read_text())
    assert (row["selector"], row["tfv"], row["mev"]) == ("dual", "oracle:1", "oracle:1")
    assert tomllib.loads((out / CONFIG_FILE).read_text())["study-verifiers"]["qualities"] == "1.0"
    assert len(scripted) == 5  # one backend per command run


def test_demo_takes_the_shared_options_and_records_its_ablation(tmp_path, scripted):
    out = tmp_path / "demo"
    result = CliRunner().invoke(app, ["demo", "--out", str(out), "--episodes", "1", "--modes", "greedy,vote",
                                      "--K", "2", "--P", "1", "--max-new-tokens", "9", "--threads", "1"])
    assert result.exit_code == 0, result.output
    # it says what one episode can and cannot show, where the report is, and what to run next
    assert "what this shows: on 1 episode each SR moves in steps of 100 points" in result.output
    assert "cannot rank the selectors" in result.output and f"report: {out / 'ablation' / 'report.html'}" in result.output
    assert result.output.rstrip().splitlines()[-1].startswith(f"next: {REAL_DATA_EVAL}")
    recorded = tomllib.loads((out / "ablation" / CONFIG_FILE).read_text())
    assert recorded["ablate"] == {"modes": "greedy,vote"} and recorded["data"] == str(out / "world")
    assert (recorded["split"], recorded["limit"], recorded["K"], recorded["max_new_tokens"]) == ("val_unseen", 1, 2, 9)
    assert scripted == [BackendSpec(adapter="world", threads=1)]
    again = tmp_path / "again"  # `dvvln ablate --config` runs the demo's ablation again
    result = CliRunner().invoke(app, ["ablate", "--config", str(out / "ablation" / CONFIG_FILE), "--out", str(again)])
    assert result.exit_code == 0, result.output
    assert _records(again / "vote") == _records(out / "ablation" / "vote")


def test_the_demos_next_command_names_the_data_it_needs(tmp_path, monkeypatch):
    monkeypatch.setenv("DVVLN_DATA", str(tmp_path))
    assert next_command(None) == f"{REAL_DATA_EVAL}  (data: {tmp_path.resolve()})"
    monkeypatch.setenv("DVVLN_DATA", str(tmp_path / "missing"))
    assert next_command(None).startswith(f"{REAL_DATA_EVAL} --data DIR")


@pytest.mark.parametrize("command", ["eval", "ablate", "sweep", "study verifiers"])
@pytest.mark.parametrize("option, message", [(["--K", "0"], "--K must be >= 1, got 0"),
                                             (["--P", "-1"], "--P must be >= 1, got -1"),
                                             (["--selector", "bogus"], "unknown selector 'bogus'"),
                                             (["--threads", "0"], "--threads must be >= 1"),
                                             (["--backend", "openai"], "needs --base-url"),
                                             (["--adapter", "no-such-adapter"], "neither a directory nor")])
def test_bad_values_are_one_line_errors_before_anything_loads(command, option, message, line_world, tmp_path,
                                                              monkeypatch):
    if option[0] == "--selector" and command in ("ablate", "study verifiers"):
        option = ["--modes" if command == "ablate" else "--selectors", "bogus"]
        message = "unknown selector 'bogus'" if command == "ablate" else "--selectors: bogus not among"

    def never(spec):
        raise AssertionError("a backend was built")

    monkeypatch.setattr("dvvln.eval.backends.build_backend", never)
    out = tmp_path / "x"
    result = CliRunner().invoke(app, [*command.split(), "--data", str(line_world), "--out", str(out), *option])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], result.output
    assert not out.exists()


def test_a_bad_value_in_the_file_names_the_file(line_world, tmp_path):
    config = tmp_path / "bad.toml"
    config.write_text("K = 0\n")
    result = CliRunner().invoke(app, ["eval", "--config", str(config), "--data", str(line_world),
                                      "--out", str(tmp_path / "x")])
    assert result.exit_code == 2 and f"error: {config}: --K must be >= 1" in result.output
    result = CliRunner().invoke(app, ["eval", "--config", str(config), "--data", str(line_world), "--K", "2",
                                      "--P", "0", "--out", str(tmp_path / "x")])
    assert result.exit_code == 2 and "error: --P must be >= 1" in result.output  # the command line's own mistake
    result = CliRunner().invoke(app, ["eval", "--config", str(tmp_path / "none.toml"), "--out", str(tmp_path / "x")])
    assert result.exit_code == 2 and "no such config file" in result.output


def test_settings_from_resolves_the_adapter_order():
    assert settings_from({"backend": {"adapter": "world"}}).option_order == "left-to-right"
    assert settings_from({}).option_order is None
    assert settings_from({"backend": {"adapter": "world"}, "option_order": "straight-first"}).option_order == "straight-first"
