"""Shared helpers for the planner tests."""

from __future__ import annotations

import torch


def save_tiny_llama_and_clip(root):
    """Save a real (tiny) Llama with our tokenizer and a real (tiny) CLIP vision tower under
    ``root/llm`` and ``root/clip``, as ``from_pretrained`` will find them; returns
    ``(llm_dir, vision_dir, llama, clip)``."""
    from transformers import CLIPVisionConfig, CLIPVisionModel, LlamaConfig, LlamaForCausalLM

    from planner.vlm.tokenizer import build_tokenizer

    tok = build_tokenizer(vocab_size=400)
    llm_dir, vis_dir = root / "llm", root / "clip"
    torch.manual_seed(1)
    llama = LlamaForCausalLM(
        LlamaConfig(
            vocab_size=len(tok),
            hidden_size=48,
            intermediate_size=96,
            num_hidden_layers=1,
            num_attention_heads=4,
            num_key_value_heads=4,
            pad_token_id=tok.pad_token_id,
        )
    )
    llama.save_pretrained(llm_dir)
    tok.save_pretrained(llm_dir)
    clip = CLIPVisionModel(
        CLIPVisionConfig(
            hidden_size=24,
            intermediate_size=48,
            num_hidden_layers=1,
            num_attention_heads=2,
            image_size=32,
            patch_size=16,
        )
    )
    clip.save_pretrained(vis_dir)
    return llm_dir, vis_dir, llama, clip
