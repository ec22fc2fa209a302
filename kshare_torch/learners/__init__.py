"""The learners: a registry (`registry`), a tabular base (`base`) and one module per learner."""
