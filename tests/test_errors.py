"""The one error base and exit-status mapping of the CLIs (`adadex_drake.errors`)."""

import pytest

from adadex_drake.data.schema import SchemaError
from adadex_drake.errors import INPUT_ERRORS, AdadexError, CliExit, RobotError, exit_code, exit_with
from adadex_drake.eval.hardware_episode import HardwareEpisodeError
from adadex_drake.eval.merge import MergeError
from adadex_drake.eval.methods import MethodError
from adadex_drake.models.checkpoints import CheckpointError
from adadex_drake.objects import MeshImportError, MissingDependencyError, UnknownObjectError
from adadex_drake.rl.policy import PolicyNotFoundError
from adadex_drake.systems.hardware_safety import HardwareStartupError
from adadex_drake.systems.lcm_serializer import MessageLayoutError
from adadex_drake.training.errors import DataError, RunMismatchError, TrainingError


@pytest.mark.parametrize("cls,builtin", [
    (MeshImportError, ValueError), (UnknownObjectError, KeyError), (MissingDependencyError, ImportError),
    (MethodError, ValueError), (MergeError, ValueError), (SchemaError, ValueError),
    (CheckpointError, RuntimeError), (TrainingError, RuntimeError), (DataError, RuntimeError),
    (RunMismatchError, RuntimeError), (MessageLayoutError, ValueError), (PolicyNotFoundError, FileNotFoundError)])
def test_bad_input_errors_share_the_base_keep_their_builtin_and_exit_2(cls, builtin):
    e = cls("napkin.obj", "flat") if cls is MeshImportError else cls("the reason")
    assert isinstance(e, AdadexError) and isinstance(e, builtin) and exit_code(e) == 2


@pytest.mark.parametrize("cls", [HardwareStartupError, HardwareEpisodeError])
def test_a_robot_that_does_not_answer_exits_3(cls):
    e = cls("no status on ADADEX_HAND_STATUS")
    assert isinstance(e, RobotError) and isinstance(e, RuntimeError) and exit_code(e) == 3


def test_builtin_input_errors_exit_2_and_others_are_not_reported(capsys):
    assert all(exit_code(t("x")) == 2 for t in INPUT_ERRORS)
    with pytest.raises(TypeError, match="ZeroDivisionError"):
        exit_code(ZeroDivisionError("a bug, not bad input"))
    with pytest.raises(CliExit) as info:
        exit_with(UnknownObjectError("unknown object 'mug_99'"), "python -m adadex_drake.collect: error")
    assert info.value.code == 2 and str(info.value) == "python -m adadex_drake.collect: error: unknown object 'mug_99'"
    assert capsys.readouterr().err == "python -m adadex_drake.collect: error: unknown object 'mug_99'\n"
