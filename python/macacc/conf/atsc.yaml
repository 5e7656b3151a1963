# The BenchMARL task macacc.benchmarl.MacaccTask.ATSC: the keyword
# arguments of macacc.atsc_v0.parallel_env (any [atsc] key of `macacc config --env atsc`).
episode_steps: 720
