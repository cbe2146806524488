"""SFT samples as model tensors: the inference prompt, then the answer; labels on the answer only."""

from __future__ import annotations

import pytest
import torch
from _finetune_helpers import make_world, tiny_vlm_dir

from kept_lib.finetune.batches import IGNORE_INDEX
from kept_lib.finetune.encoding import EncodedSFTDataset, SFTEncoder
from kept_lib.finetune.samples import build_stage_a_samples, build_stage_b_samples, build_stage_c_samples
from kept_lib.finetune.sft_files import sample_images


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    return root, make_world(root, n_scenes=3, clips_per_scene=2, seed=0)


@pytest.fixture(scope="module")
def processor():
    from kept_lib.vlm.backbone import load_vlm

    _, proc = load_vlm(tiny_vlm_dir(), device="cpu", for_training=True)
    return proc


@pytest.mark.parametrize("stage", ["a", "b", "c"])
def test_labels_mask_everything_but_the_answer(world, processor, stage):
    from kept_lib.vlm.chat_encoding import encode_messages

    root, t = world
    samples = {
        "a": lambda: build_stage_a_samples(t["vqa"], t["finetune"], root),
        "b": lambda: build_stage_b_samples(t["finetune"], include_ego_status=True),
        "c": lambda: build_stage_c_samples(t["finetune_sft"], t["retrieve_finetune"], t["kb"], top_k=2,
                                           include_ego_status=True),
    }[stage]()
    enc = SFTEncoder(processor, root, (56, 56))
    ds = EncodedSFTDataset(samples[:3], enc)
    for s, item in zip(samples[:3], (ds[i] for i in range(3))):
        ids, labels = item["input_ids"], item["labels"]
        prompt = encode_messages(processor, enc.chat(s), None, add_generation_prompt=True)["input_ids"][0]
        n = prompt.shape[0]
        assert torch.equal(ids[:n], prompt)  # exactly the inference prompt, then the answer
        assert (labels[:n] == IGNORE_INDEX).all()  # system, user text, image tokens: all masked
        assert (labels[n:] != IGNORE_INDEX).all() and torch.equal(labels[n:], ids[n:])
        assert processor.tokenizer.decode(ids[n:]) == s["answer"] + "<|im_end|>"
        # only the last assistant turn is supervised: the exemplars' answer turns sit in the masked prompt
        turns = processor.tokenizer.decode(ids[:n]).count("<|im_start|>assistant")
        assert turns == len(s["exemplar_ids"]) + 1
        image_id = processor.image_token_id
        n_img = len(sample_images(s))
        assert int((ids == image_id).sum()) == 4 * n_img  # 56x56 -> 2x2 visual tokens per image
        assert not (labels == image_id).any()
        assert item["image_grid_thw"].shape == (n_img, 3)
        assert torch.equal(item["mm_token_type_ids"].bool(), ids == image_id)


def test_every_answer_supervises_each_assistant_turn_as_it_stands_in_the_prompt(world, processor):
    root, t = world
    samples = build_stage_c_samples(t["finetune_sft"], t["retrieve_finetune"], t["kb"], top_k=2,
                                    include_ego_status=True)[:2]
    last = SFTEncoder(processor, root, (56, 56))
    every = SFTEncoder(processor, root, (56, 56), supervise="every_answer")
    tok = processor.tokenizer
    for s in samples:
        a, b = last.encode(s), every.encode(s)
        assert torch.equal(a["input_ids"], b["input_ids"])  # the same sequence; only the labels differ
        supervised = b["labels"] != IGNORE_INDEX
        assert torch.equal(b["labels"][supervised], b["input_ids"][supervised])
        assert torch.equal(b["labels"][a["labels"] != IGNORE_INDEX], a["labels"][a["labels"] != IGNORE_INDEX])
        # the labelled runs, in order, are the assistant turns' contents, each closed by <|im_end|>
        runs, cur = [], []
        for i, on in enumerate(supervised.tolist()):
            if on:
                cur.append(int(b["input_ids"][i]))
            elif cur:
                runs.append(cur)
                cur = []
        runs.append(cur)
        answers = [c if isinstance(c := m["content"], str) else "".join(it["text"] for it in c)
                   for m in s["messages"] if m["role"] == "assistant"] + [s["answer"]]
        assert [tok.decode(r) for r in runs] == [ans + "<|im_end|>" for ans in answers]
        assert len(runs) == len(s["exemplar_ids"]) + 1
        assert not (b["labels"] == processor.image_token_id).any()


def test_every_answer_refuses_a_prompt_whose_turns_it_cannot_find(world, processor):
    from kept_lib.engine.stage_api import StageInputError

    root, t = world
    s = build_stage_c_samples(t["finetune_sft"], t["retrieve_finetune"], t["kb"], top_k=1, include_ego_status=True)[0]
    enc = SFTEncoder(processor, root, (56, 56), supervise="every_answer")
    enc.assistant_header = [processor.tokenizer.convert_tokens_to_ids("<|im_end|>")]  # a header no turn has
    with pytest.raises(StageInputError, match="assistant turns could not be located"):
        enc.encode(s)
    with pytest.raises(ValueError, match="supervise"):
        SFTEncoder(processor, root, (56, 56), supervise="all")


def test_loader_workers_encode_the_same_sft_batches(world, processor):
    """Stage C micro-batches (images, pixels, labels) collated in 2 spawned workers equal those made here."""
    import functools

    from kept_lib.finetune.batches import collate_items
    from kept_lib.training.loader import prepared

    root, t = world
    samples = build_stage_c_samples(t["finetune_sft"], t["retrieve_finetune"], t["kb"], top_k=2,
                                    include_ego_status=True)
    ds = EncodedSFTDataset(samples[:3], SFTEncoder(processor, root, (56, 56)))
    assert len(ds) == 3
    micro = [[0, 1], [2], [1, 0]]
    fn = functools.partial(collate_items, ds, ds.encoder.pad_id)
    ref, got = list(prepared(fn, micro, workers=0)), list(prepared(fn, micro, workers=2))
    assert len(ref) == len(got) == 3
    for a, b in zip(ref, got):
        assert a.keys() == b.keys() and "pixel_values" in a
        assert all(torch.equal(a[k], b[k]) for k in a)
