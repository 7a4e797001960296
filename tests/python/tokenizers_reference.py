"""Hugging Face `tokenizers` (the Python package) as the reference for the trainer's instruction tokenizer.

usage: python3 tokenizers_reference.py TEXTS_FILE TOKENIZER_JSON [--train-bpe]
  --train-bpe: first train a small byte-pair-encoding tokenizer on TEXTS_FILE (whitespace pre-tokenizer,
               no lower-casing, so it differs from the shipped WordPiece one) and save it to TOKENIZER_JSON.
Prints a JSON list: for each non-empty line of TEXTS_FILE, the ids the tokenizer gives it without special
tokens.
"""
import json
import sys

from tokenizers import Tokenizer, models, pre_tokenizers, trainers


def main(texts_file, tokenizer_json, train_bpe):
    with open(texts_file, encoding="utf-8") as f:
        lines = [line.rstrip("\n") for line in f if line.strip()]
    if train_bpe:
        tokenizer = Tokenizer(models.BPE(unk_token="<unk>"))
        tokenizer.pre_tokenizer = pre_tokenizers.Whitespace()
        trainer = trainers.BpeTrainer(
            vocab_size=120, special_tokens=["<unk>", "<s>"], show_progress=False
        )
        tokenizer.train_from_iterator(lines, trainer=trainer)
        tokenizer.save(tokenizer_json)
    tokenizer = Tokenizer.from_file(tokenizer_json)
    print(json.dumps([tokenizer.encode(line, add_special_tokens=False).ids for line in lines]))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], "--train-bpe" in sys.argv[3:])
