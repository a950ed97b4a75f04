"""Tests of the embedded VLM's language side: the instruction grammar, the
task reasoning on hand-made scene graphs, and the prompt data files."""

import shutil

import numpy as np
import pytest

from novaplan_drake.backends.vlm import contracts
from novaplan_drake.backends.vlm.instructions import (
    AssemblyTask,
    InstructionParseError,
    SearchTask,
    SingleActionTask,
    SortTask,
    StackTask,
    parse_instruction,
)
from novaplan_drake.backends.vlm.protocol import CONTRACT_NAMES
from novaplan_drake.backends.vlm.scene_graph import (
    PerceivedObject,
    SceneGraph,
)
from novaplan_drake.backends.vlm.task_state import task_state
from novaplan_drake.types import Action

S = 0.0508
RGBY = ("block_red", "block_green", "block_blue", "block_yellow")


class TestInstructionGrammar:
    @pytest.mark.parametrize("text", [
        "stack the blocks: red at the bottom, then green, blue, yellow",
        "Stack the red, green, blue and yellow blocks in that order from "
        "the bottom",
        "Stack the yellow, blue, green and red blocks from the top.",
        "Build a tower with red at the bottom, followed by green, blue and "
        "yellow on top",
        "Stack the green cube on the red cube, then the blue block on the "
        "green block, and the yellow block on the blue block.",
    ])
    def test_stacking_forms(self, text):
        """Every documented stacking form gives the bottom-to-top order."""
        assert parse_instruction(text) == StackTask(RGBY)

    @pytest.mark.parametrize("text", [
        "Put each block into the container of the matching color.",
        "Put every block in the bin of the same colour",
        "Sort the blocks by colour into the bins",
    ])
    def test_sorting_forms(self, text):
        """NovaPlan's goal string and its variants are colour sorting."""
        assert parse_instruction(text) == SortTask()

    def test_search_and_assembly_forms(self):
        """Search names its target and placement; assembly its order."""
        assert parse_instruction(
            "Find the blue block hidden in one of the drawers and place it "
            "on top of the other drawer.") == SearchTask(
            "block_blue", place_relation="on", place_target="other_drawer")
        assert parse_instruction("Open the drawer and retrieve the hidden "
                                 "mug").target == "mug"
        task = parse_instruction("Insert the yellow peg, then the purple U, "
                                 "the blue U and the green bridge into the "
                                 "red board")
        assert task == AssemblyTask(("peg_yellow", "u_purple", "u_blue",
                                     "bridge_green"), "board_red")
        assert parse_instruction("Pick up the yellow object and insert "
                                 "it.").order == ("object_yellow",)

    def test_single_sub_goal(self):
        """A plain sub-goal sentence is a one-step task."""
        task = parse_instruction("put the red block into the red bin")
        assert isinstance(task, SingleActionTask)
        assert (task.action.track_object, task.action.target,
                task.action.relation) == ("block_red", "bin_red", "in")

    def test_one_drawer_is_a_single_sub_goal(self):
        """NovaFlow's drawer opening names the cabinet's drawers."""
        task = parse_instruction("Open the right drawer.")
        assert isinstance(task, SingleActionTask)
        assert (task.action.verb, task.action.track_object) == (
            "open", "drawer_right")
        task = parse_instruction("close the left drawer")
        assert (task.action.verb, task.action.track_object) == (
            "close", "drawer_left")

    @pytest.mark.parametrize("text, problem", [
        ("open the top drawer", "drawers"),
        ("stack the blocks: red at the bottom, then pink", "'pink' is not"),
        ("Stack the green block on the red block, then the blue block on "
         "the red block", "two blocks on one block"),
        ("Stack the red, red and blue blocks", "appears twice"),
        ("Put each block somewhere of the matching color", "colour sorting"),
        ("Look into the drawers", "drawers"),
        ("make me a sandwich", "neither a benchmark task"),
        ("", "empty"),
    ])
    def test_errors_name_the_problem(self, text, problem):
        """What the grammar cannot read fails with the reason and forms."""
        with pytest.raises(InstructionParseError) as error:
            parse_instruction(text)
        assert problem in str(error.value)
        assert "Accepted forms" in str(error.value)


def block(name, x, y, support="table", relation="on", layer=0):
    return PerceivedObject(name, "block", name.split("_")[1],
                           np.array([x, y, S / 2 + layer * S]), 0.0,
                           np.full(3, S), support=support, relation=relation)


def bin_(name, x, y):
    return PerceivedObject(name, "bin", name.split("_")[1],
                           np.array([x, y, 0.0325]), 0.0,
                           np.array([0.16, 0.16, 0.065]), support="table",
                           relation="on")


def graph(*objects):
    return SceneGraph({o.name: o for o in objects}, camera=None,
                      image_size=(640, 360))


class TestTaskState:
    def test_sorting_respects_completed_and_obstructed(self):
        """Sorted blocks stay; a block on a pending one moves first."""
        scene = graph(bin_("bin_red", 0.3, 0.2), bin_("bin_blue", 0.5, 0.2),
                      block("block_red", 0.3, 0.2, "bin_red", "in"),
                      block("block_blue", 0.4, -0.1),
                      block("block_yellow", 0.4, -0.1, "block_blue", "on", 1))
        state = task_state(SortTask(), scene)
        assert state.completed == ("red block into the red bin",)
        assert not state.complete
        (step,) = state.steps
        assert step.kind == "clear"
        assert step.action.track_object == "block_yellow"
        assert state.ordering_dependencies

    def test_search_explores_drawers_then_retrieves(self):
        """Unseen target: open the drawers not yet opened, one by one."""
        task = SearchTask("block_blue", place_relation="on",
                          place_target="other_drawer")
        empty = graph(block("block_red", 0.4, 0.0))
        state = task_state(task, empty)
        assert not state.plan_in_advance
        assert [s.action.track_object for s in state.steps] == [
            "drawer_left", "drawer_right"]
        opened = (Action("Open the left drawer.", "drawer_left", verb="open"),)
        state = task_state(task, empty, opened)
        assert [s.action.track_object for s in state.steps] == [
            "drawer_right"]
        found = graph(block("block_blue", 0.4, 0.0))
        state = task_state(task, found, opened)
        (step,) = state.steps
        assert (step.action.track_object, step.action.target,
                step.action.relation) == ("block_blue", "drawer_right",
                                          "on")

    def test_assembly_follows_the_order(self):
        """Parts go in the stated order; executed inserts count as done."""
        task = AssemblyTask(("peg_yellow", "u_purple"), "board_red")
        history = (Action("Insert the yellow peg into the red board.",
                          "peg_yellow", verb="insert"),)
        state = task_state(task, graph(), history)
        (step,) = state.steps
        assert (step.action.track_object, step.action.verb) == (
            "u_purple", "insert")
        assert state.completed == ("insert the yellow peg into the red "
                                   "board",)


class TestPromptFiles:
    def test_prompts_are_versioned_data_files(self):
        """Every contract's prompt comes from prompts/, of one version."""
        prompts = contracts.load_prompts()
        assert prompts.version == contracts.PROMPT_CONTRACT_VERSION
        assert set(prompts.user_templates) == set(CONTRACT_NAMES)
        assert (contracts.PROMPTS_DIR / "manifest.yaml").is_file()
        system, user = contracts.render_prompt(
            "action_proposal", goal="g", history="(none)",
            planned_actions="(none)", horizon=1, num_proposals=2,
            constraint_context="(none)")
        assert system.startswith(prompts.preamble)
        assert "obstruction" in user and "ordering dependencies" in user
        _, video = contracts.render_prompt(
            "video_prompt_extension", action="a", track_object="o",
            language="English")
        assert "do not mention robots" in video

    def test_bad_prompt_files_are_refused(self, tmp_path):
        """A file of another version or with an unknown field fails."""
        folder = tmp_path / "prompts"
        shutil.copytree(contracts.PROMPTS_DIR, folder)
        path = folder / "task_complete.yaml"
        text = path.read_text()
        path.write_text(text.replace(contracts.PROMPT_CONTRACT_VERSION,
                                     "novaplan_drake-vlm-v0"))
        with pytest.raises(contracts.PromptFileError, match="version"):
            contracts.load_prompts(folder)
        path.write_text(text.replace("$goal", "$objective"))
        with pytest.raises(contracts.PromptFileError, match="objective"):
            contracts.load_prompts(folder)
