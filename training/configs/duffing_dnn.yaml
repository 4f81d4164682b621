# Single-layer DNN on the unforced double-well Duffing dataset; the input enters x2.
dataset: {recipe: datasets/duffing.yaml, dir: datasets/generated/duffing}
model:
  kind: dnn
  A: -1.0
  input_mode: direct
  input_matrix: [[0.0], [1.0]]
  sigma: {name: sigmoid, a: 4.0, b: 1.0, c: 2.0}
windows: {length: 20, stride: 10, batch_size: 32}
train: {mode: free-run, lr: 0.05, max_epochs: 20, patience: 5}
eval: {baselines: [linear, mlp], mlp: {max_epochs: 20}}
name: dnn
out: runs/train-duffing
