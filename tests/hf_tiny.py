"""A tiny random-weight LLaVA saved as a local model directory, built fully offline.

Only for tests of the Hugging Face backend: nothing is downloaded. The tokenizer is a byte-level
BPE with no merges (one token per byte, plus the special tokens), built in memory; the image
processor shrinks every image to 28 x 28 px, which the 14 px patches of the vision tower cut
into 4 patches, hence 4 image tokens per image (CLS dropped by the "default" feature selection).
LLaVA needs only torch (plus Pillow for its image processor), unlike Qwen2-VL and friends,
whose processors also need torchvision.
"""
from __future__ import annotations

from pathlib import Path

IMAGE_PX = 28
PATCH_PX = 14
IMAGE_TOKENS = (IMAGE_PX // PATCH_PX) ** 2  # the processor's and the model's count must agree
HIDDEN = 32
LAYERS = 2
# Weights of std 1 (transformers' default is 0.02): a near-zero random model writes the same
# answer whatever its prompt or images, which would hide batching and padding bugs.
INIT_STD = 1.0
SPECIAL = ("<pad>", "<s>", "</s>", "<image>")  # ids 0..3, ahead of the 256 byte tokens
# Messages of {"role", "content": [{"type": "image"} | {"type": "text", "text"}]}; images
# become the placeholder the processor expands to IMAGE_TOKENS copies.
CHAT_TEMPLATE = (
    "{{ bos_token }}{% for m in messages %}{{ m['role'] }}: "
    "{% for c in m['content'] %}{% if c['type'] == 'image' %}<image>"
    "{% else %}{{ c['text'] }}{% endif %}{% endfor %}{{ '\\n' }}{% endfor %}"
    "{% if add_generation_prompt %}assistant: {% endif %}"
)


def _tokenizer():
    """Byte-level BPE tokenizer: SPECIAL, then the 256 byte symbols, no merges."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    symbols = list(SPECIAL) + sorted(pre_tokenizers.ByteLevel.alphabet())
    bpe = models.BPE(vocab={s: i for i, s in enumerate(symbols)}, merges=[])
    core = Tokenizer(bpe)
    core.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    core.decoder = decoders.ByteLevel()
    core.add_special_tokens(list(SPECIAL))
    return PreTrainedTokenizerFast(
        tokenizer_object=core, pad_token="<pad>", bos_token="<s>", eos_token="</s>",
        extra_special_tokens={"image_token": "<image>"})


def _processor(tokenizer):
    """LLaVA processor: images to (3, IMAGE_PX, IMAGE_PX) pixels, each <image> placeholder to
    IMAGE_TOKENS tokens (patches + 1 CLS, less the CLS that "default" selection drops)."""
    from transformers import CLIPImageProcessorPil, LlavaProcessor

    images = CLIPImageProcessorPil(size={"shortest_edge": IMAGE_PX},
                                   crop_size={"height": IMAGE_PX, "width": IMAGE_PX})
    return LlavaProcessor(image_processor=images, tokenizer=tokenizer, patch_size=PATCH_PX,
                          vision_feature_select_strategy="default",
                          num_additional_image_tokens=1, chat_template=CHAT_TEMPLATE)


def _config(tokenizer):
    """LLaVA config: a CLIP vision tower and a Llama text model, HIDDEN wide, LAYERS deep."""
    from transformers import CLIPVisionConfig, LlamaConfig, LlavaConfig

    small = dict(hidden_size=HIDDEN, intermediate_size=2 * HIDDEN, num_hidden_layers=LAYERS,
                 num_attention_heads=2)
    vision = CLIPVisionConfig(image_size=IMAGE_PX, patch_size=PATCH_PX, **small)
    text = LlamaConfig(vocab_size=len(tokenizer), num_key_value_heads=2,
                       max_position_embeddings=4096, initializer_range=INIT_STD,
                       pad_token_id=tokenizer.pad_token_id, bos_token_id=tokenizer.bos_token_id,
                       eos_token_id=tokenizer.eos_token_id, **small)
    return LlavaConfig(vision_config=vision, text_config=text,
                       image_token_index=tokenizer.convert_tokens_to_ids("<image>"),
                       image_seq_length=IMAGE_TOKENS,
                       vision_feature_select_strategy="default", vision_feature_layer=-1)


def build_tiny_vlm(path, seed: int = 0) -> Path:
    """Save a tiny random LLaVA (weights, config, tokenizer, processor) under ``path``.

    The weights come from ``seed`` (torch's global RNG is forked, so callers' draws are
    untouched); the same seed gives the same model. Returns the directory.
    """
    import torch
    from transformers import LlavaForConditionalGeneration

    path = Path(path)
    tokenizer = _tokenizer()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = LlavaForConditionalGeneration(_config(tokenizer))
    model.save_pretrained(path)
    _processor(tokenizer).save_pretrained(path)
    return path
