"""What every script needs besides its algorithm, written once, as CleanRL's scripts import
cleanrl_utils. A reader who wants to know what is computed never needs to open it.

- runfolder: the run folder's name and files, the run's summary, completed.json, and the reader
  that benchmarks use;
- checkpoints: checkpoints and saved models, resuming, random streams, the stop on divergence;
- logs: TensorBoard's hyperparameter table, HParams and event trimming, phase timings, the progress line;
- episodes: each env's running return and every finished episode;
- cli: presets, the command line and its one-line refusals;
- checks: the checks of flags, environments, memory and the runs folder;
- envs: the vector envs of --vector-mode, EnvPool's adapter among them;
- evaluation: a trained or saved policy's evaluation episodes;
- gradients: one optimizer step on a script's loss, eager or compiled from it (--compile);
- numpy_nets: acting in numpy, derived from a torch network's layers and checked against it;
- processes: --pipeline's second process and the memory it shares with the learner;
- rollouts: where a PPO script's rollouts come from (its collector here, or --pipeline's), its checkpoint;
- training: a run's set-up and teardown around a script's loop.
"""
