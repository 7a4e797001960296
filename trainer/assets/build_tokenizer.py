"""Builds `libero_tokenizer.json`, the instruction tokenizer `train` uses by default, with Hugging Face's
`tokenizers` (pip install tokenizers): a lower-casing WordPiece tokenizer whose vocabulary is LIBERO's task
vocabulary — every word of `libero_instructions.txt` (the `(:language ...)` lines of the 130 LIBERO task
files, de-duplicated) — plus every printable ASCII character, alone and as a `##` continuation.

WordPiece takes the longest vocabulary piece at each step, so a LIBERO word is one token and any other
ASCII word splits into pieces (a LIBERO word it starts with, then characters): nothing ASCII is unknown,
and word order is kept. Only a non-ASCII character becomes [UNK].

The vocabulary is listed, not trained, so the file is the same bytes on every run:
python3 build_tokenizer.py (from this directory).
"""

import string

from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers

SPECIALS = ["[PAD]", "[UNK]"]
# What the pre-tokenizer can hand over: lower-case letters, digits and punctuation (BERT's pre-tokenizer
# makes each punctuation mark a word of its own, but a continuation of it keeps the vocabulary closed).
ALPHABET = string.ascii_lowercase + string.digits + string.punctuation


def main() -> None:
    with open("libero_instructions.txt", encoding="utf-8") as f:
        instructions = [line.strip() for line in f if line.strip()]
    normalizer = normalizers.Sequence(
        [normalizers.NFD(), normalizers.Lowercase(), normalizers.StripAccents()]
    )
    pre_tokenizer = pre_tokenizers.BertPreTokenizer()
    words = set()
    for line in instructions:
        for word, _ in pre_tokenizer.pre_tokenize_str(normalizer.normalize_str(line)):
            words.add(word)
    pieces = SPECIALS + list(ALPHABET) + ["##" + c for c in ALPHABET]
    pieces += sorted(words - set(pieces))
    tokenizer = Tokenizer(
        models.WordPiece(vocab={p: i for i, p in enumerate(pieces)}, unk_token="[UNK]")
    )
    tokenizer.normalizer = normalizer
    tokenizer.pre_tokenizer = pre_tokenizer
    tokenizer.decoder = decoders.WordPiece()
    assert tokenizer.token_to_id("[PAD]") == 0, "padding must be token 0"
    tokenizer.save("libero_tokenizer.json", pretty=True)
    print(f"{tokenizer.get_vocab_size()} tokens: {len(words)} words from {len(instructions)} instructions")


if __name__ == "__main__":
    main()
