import json
import subprocess
import sys

from fasm.provenance import NOT_A_CHECKOUT, config_hash, git_commit, machine_line, provenance
from fasm.scenario import load_scenario, scenario_to_toml


def test_provenance_names_the_version_the_commit_the_configuration_and_the_machine():
    text = scenario_to_toml(load_scenario("exp1-large-fast"))
    block = provenance(text)
    assert set(block) == {"fasm_version", "git_commit", "config_sha256", "machine"}
    assert block["fasm_version"] != "not installed"
    assert block["config_sha256"] == config_hash(text) and len(block["config_sha256"]) == 16
    assert "cores" in block["machine"] and "Python" in block["machine"] and "proxsuite" in block["machine"]
    json.dumps(block)  # it goes into JSON files as it is


def test_the_commit_is_the_checkouts_head_or_says_it_is_not_a_checkout():
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True)
    commit = git_commit()
    if head.returncode == 0:
        assert commit.removesuffix("+dirty") == head.stdout.strip()
    else:
        assert commit == NOT_A_CHECKOUT


def test_a_changed_configuration_changes_the_hash():
    a = scenario_to_toml(load_scenario("exp1-large-fast"))
    b = scenario_to_toml(load_scenario("exp1-small-fast"))
    assert config_hash(a) != config_hash(b) and config_hash(a) == config_hash(a)


def test_the_machine_line_is_one_line():
    assert "\n" not in machine_line() and sys.version.split()[0] in machine_line()
