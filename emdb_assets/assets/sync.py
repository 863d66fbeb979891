"""Sync assets: each sequence's EM stream on the phone's clock (the clap in audio and EM) and
resampled to the video frames, with the selected person's 2D keypoints."""

import dagster as dg

from emdb_assets.assets.raw import raw_sequence
from emdb_assets.automation import FOLLOWS_INPUTS
from emdb_assets.data_versions import input_aware_version
from emdb_assets.metadata import Pictures
from emdb_assets.partitions import sequence_partitions
from emdb_assets.resources import CaptureRoots
from emdb_core.ingest.layout import split_sequence_key
from emdb_core.render.plots import twin_plot_png
from emdb_core.sync.streams import SequenceSync, clap_signals, sync_sequence


def clap_png(streams: SequenceSync) -> bytes:
    """The audio envelope and the EM kink score around the clap on the phone clock."""
    (t_audio, audio), (t_em, em) = clap_signals(streams)
    return twin_plot_png((t_audio, audio, "audio envelope"), (t_em, em, "EM wrist kink score"),
                         "clap, EM shifted by the clock offset", "phone clock [s]", "audio envelope", "EM kink score")


# The clap must stand out of the noise (docs/checks.md): the largest of ~10⁵ noise samples of the search
# window reaches about 6 SD at the 99.9th percentile, and 15 leaves room for a clap half as loud. The EM
# radio loses about 2 % of its samples in bursts; a fifth missing is a failed link, not loss.
MIN_CLAP_SNR = 15.0
MAX_MISSING_SHARE = 0.2


@dg.asset(group_name="sync", code_version="1", partitions_def=sequence_partitions, deps=[raw_sequence],
          automation_condition=FOLLOWS_INPUTS,
          check_specs=[dg.AssetCheckSpec("clap_and_packets", asset="synced_streams", blocking=True,
                                         partitions_def=sequence_partitions)])
def synced_streams(context: dg.AssetExecutionContext, roots: CaptureRoots):
    """EM->phone clock offset from the clap and the EM resampled to the video frames."""
    subject, sequence = split_sequence_key(context.partition_key)
    raw = roots.raw / subject / sequence
    streams = sync_sequence(raw)
    missing = streams.em.missing_fraction
    ok = streams.sync.confidence >= MIN_CLAP_SNR and missing < MAX_MISSING_SHARE
    return dg.MaterializeResult(
        value=streams.streams(), data_version=input_aware_version(context, roots.fingerprint(raw)),
        metadata={"clock_offset_s": streams.sync.offset_s,
                  "clap_audio_s": streams.sync.audio.time_s, "clap_em_s": streams.sync.em.time_s,
                  "clap_confidence": streams.sync.confidence, "missing_fraction": missing,
                  "keypoint_frames_with_several_people": streams.keypoints.choices,
                  "keypoint_frames_without_detection": streams.keypoints.empty,
                  "frames": len(streams.em.frame_times_s),
                  **Pictures.of_context(roots.outputs, context)("clap_alignment", clap_png(streams), "clap")},
        check_results=[dg.AssetCheckResult(check_name="clap_and_packets", passed=bool(ok), metadata={
            "clap_confidence": streams.sync.confidence, "missing_fraction": missing})])
