"""The proposed method's task-independent model: counts and reward averages (`counts`), the
three parts of sharing (`sharing`), sharing every K ticks (`delay`), the exchange between
processes (`exchange`) and the model as a TorchRL env (`env`)."""
