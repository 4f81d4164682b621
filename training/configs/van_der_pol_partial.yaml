# Partial observation: only y = x1 of the Van der Pol oscillator is used (C = [1 0]).
# A linear encoder reads each window's first 5 samples of y and u and estimates x(0);
# the loss compares C x_hat with y. Evaluation scores y from sample 5 on.
dataset: {recipe: datasets/van_der_pol.yaml, dir: datasets/generated/van_der_pol}
model: {kind: multilayer, k: 64, A: -2.0, input_mode: direct,
        sigma: {name: sigmoid, a: 4.0, b: 1.0, c: 2.0}}
observe: {C: [[1.0, 0.0]], samples: 5}
windows: {length: 20, stride: 10, batch_size: 32}
train: {mode: free-run, lr: 0.01, max_epochs: 30, patience: 10, seed: 0}
eval: {baselines: [linear]}
name: dnn_y1
out: runs/train-van_der_pol-partial
