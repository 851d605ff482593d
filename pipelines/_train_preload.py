"""Imported once by the training forkserver (:mod:`pipelines.train_stage`), so that every forked
training process starts with torch, transformers, peft and the planner already imported.

Importing torch, transformers and peft costs a few seconds of CPU per process; forking from one
process that paid it once makes each training process start in milliseconds, and the import
itself runs while the dataset stages leave a core idle. Importing has no other effect: no torch
operation runs here, so torch's intra-op thread pool is not started (a forked child may still set
its own thread count, and each does: ``torch.set_num_threads(1)``), and no model, RNG or tokenizer
is created. The only other threads at this point are OpenBLAS's (from numpy) and jemalloc's
background thread (from pyarrow), both of which handle ``fork`` through their ``pthread_atfork``
handlers; cv2, which starts a thread pool of its own on import, is left to the children. The
imported objects are then frozen out of the garbage collector, so forked children neither rescan
them nor copy their pages.
"""

from __future__ import annotations

import gc

import peft  # noqa: F401
import pyarrow.parquet  # noqa: F401
import tokenizers  # noqa: F401
import torch  # noqa: F401
import transformers  # noqa: F401
from transformers import (  # noqa: F401  (the lazy submodules the VLM stages load)
    AutoModelForCausalLM,
    CLIPVisionConfig,
    CLIPVisionModel,
    LlamaConfig,
    LlamaForCausalLM,
    PreTrainedTokenizerFast,
)

import drivecore.shards  # noqa: F401
import drivecore.store  # noqa: F401
import pipelines.train_stage  # noqa: F401
import planner.train.data  # noqa: F401
import planner.train.loop  # noqa: F401
import planner.vlm.model  # noqa: F401

gc.freeze()
