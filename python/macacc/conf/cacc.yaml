# The BenchMARL task macacc.benchmarl.MacaccTask.CACC: the keyword
# arguments of macacc.cacc_v0.parallel_env (any [env] key of `macacc config`).
scenario: catchup
vehicles: 8
train_reward: true
