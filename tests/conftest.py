import torch as th

# The networks in the tests are tiny: one thread is fastest and avoids oversubscribing small CI machines.
th.set_num_threads(1)
