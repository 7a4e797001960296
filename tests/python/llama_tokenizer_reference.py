"""A small tokenizer built like Llama-2's `tokenizer.json` (LlamaTokenizerFast), as the reference for
OpenVLA's prompt encoding: BPE with byte fallback, the normalizer that prepends "▁" and turns spaces into
"▁", no pre-tokenizer, and a post-processor that puts <s> (BOS) first. Trained on the instructions given,
then used to encode OpenVLA's prompt for each of them, written here from OpenVLA's README:
"In: What action should the robot take to {instruction.lower()}?\\nOut:".

usage: llama_tokenizer_reference.py INSTRUCTIONS_FILE TOKENIZER_JSON
Prints a JSON list: per non-empty line, the ids of its prompt with special tokens.
"""
import json
import sys

from tokenizers import Tokenizer, models, normalizers, processors, trainers


def main(instructions_file, tokenizer_json):
    with open(instructions_file, encoding="utf-8") as f:
        instructions = [line.strip() for line in f if line.strip()]
    prompts = [f"In: What action should the robot take to {i.lower()}?\nOut:" for i in instructions]
    tokenizer = Tokenizer(models.BPE(unk_token="<unk>", byte_fallback=True, fuse_unk=True))
    tokenizer.normalizer = normalizers.Sequence(
        [normalizers.Prepend("\u2581"), normalizers.Replace(" ", "\u2581")])
    byte_tokens = [f"<0x{b:02X}>" for b in range(256)]
    trainer = trainers.BpeTrainer(vocab_size=340, special_tokens=["<unk>", "<s>", "</s>"] + byte_tokens,
                                  show_progress=False)
    # Train on the prompts without their last instruction, so that one has unseen pieces.
    tokenizer.train_from_iterator(prompts[:-1], trainer=trainer)
    bos = tokenizer.token_to_id("<s>")
    tokenizer.post_processor = processors.TemplateProcessing(
        single="<s> $A", special_tokens=[("<s>", bos)])
    tokenizer.save(tokenizer_json)
    print(json.dumps([tokenizer.encode(p).ids for p in prompts]))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
