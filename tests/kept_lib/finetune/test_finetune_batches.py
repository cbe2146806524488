"""SFT batches: right padding, masks and the concatenated vision tensors."""

from __future__ import annotations

from _finetune_helpers import PAD, ToySFT

from kept_lib.finetune.batches import IGNORE_INDEX, collate


def test_collate_pads_right_and_keeps_masks():
    ds = ToySFT(3, seed=0)
    batch = collate([ds[0], ds[1], ds[2]], pad_token_id=PAD)
    n = [int(ds[i]["input_ids"].shape[0]) for i in range(3)]
    assert batch["input_ids"].shape == (3, max(n))
    for i in range(3):
        assert batch["attention_mask"][i].sum() == n[i]
        assert (batch["labels"][i, n[i]:] == IGNORE_INDEX).all()
    assert batch["pixel_values"].shape == (32, 1176)  # items 0 and 2 carry one 16-patch image each
    assert batch["image_grid_thw"].tolist() == [[1, 4, 4], [1, 4, 4]]
