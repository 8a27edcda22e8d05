from lerobot.processor.factory import make_default_pre_post_processors


def make_simvla_test_replay_pre_post_processors(config, dataset_stats=None, **kwargs):
    return make_default_pre_post_processors(config, dataset_stats)
