"""Checkpoints: atomic writes, safe loading, the format, run-folder locks and RNG states."""

from ._driving import load_driving_model as load_driving_model
from ._driving import save_driving_model as save_driving_model
from ._files import CHECKPOINT_NAME as CHECKPOINT_NAME
from ._files import atomic_write as atomic_write
from ._files import atomic_write_text as atomic_write_text
from ._files import contiguous_state as contiguous_state
from ._files import load_checkpoint as load_checkpoint
from ._files import save_checkpoint as save_checkpoint
from ._folders import check_output_folder as check_output_folder
from ._format import FORMAT as FORMAT
from ._format import OLD_FORMATS as OLD_FORMATS
from ._format import format_problem as format_problem
from ._lock import LOCK_NAME as LOCK_NAME
from ._lock import clean_temp_files as clean_temp_files
from ._lock import run_lock as run_lock
from ._rng import capture_rng as capture_rng
from ._rng import restore_rng as restore_rng
from ._schema import check_checkpoint as check_checkpoint
from ._schema import check_norm_stats as check_norm_stats
from ._schema import check_state_dict as check_state_dict
from ._schema import checkpoint_error as checkpoint_error
