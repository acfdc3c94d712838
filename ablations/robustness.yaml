# paper Table III: the full model scored with 10 inference noise seeds (best, worst, mean).
# The paper names 16384 (best PDMS), 456 (worst PDMS), 3333 (best EPDMS), 65535 (worst EPDMS);
# the other six are ours.
name: robustness
title: Robustness to inference noise
paper_table: III
kind: robustness
reference: seed_0
split: test
cells:
  - {name: seed_0, label: "0", predict_seed: 0}
  - {name: seed_1, label: "1", predict_seed: 1}
  - {name: seed_42, label: "42", predict_seed: 42}
  - {name: seed_123, label: "123", predict_seed: 123}
  - {name: seed_456, label: "456", predict_seed: 456}
  - {name: seed_2024, label: "2024", predict_seed: 2024}
  - {name: seed_3333, label: "3333", predict_seed: 3333}
  - {name: seed_9999, label: "9999", predict_seed: 9999}
  - {name: seed_16384, label: "16384", predict_seed: 16384}
  - {name: seed_65535, label: "65535", predict_seed: 65535}
