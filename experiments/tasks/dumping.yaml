# The Dumping task's demonstrations: compose after a method's stack, e.g.
#   cage fit --config experiments/transport.yaml --config experiments/tasks/dumping.yaml
# (experiments/transport.yaml carries CAGE at the paper's size; this file swaps only the data.)
data:
  shards: data/dumping
