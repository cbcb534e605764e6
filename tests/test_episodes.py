"""Episode-level scores (training/episodes.py) on hand-made row sequences (0.1 s apart)."""
import numpy as np

from propvent.training import episodes as ep

#            0  1  2  3  4  5  6  7  8  9 10 11 12 13 14 15 16 17 18 19
Y = np.array([1, 1, 2, 2, 3, 3, 4, 4, 1, 1, 4, 4, 1, 1, 2, 3, 3, 1, 1, 1])
T = np.arange(len(Y)) * 0.1


def test_leads_hold_until_onset_and_start_after_the_last_event():
    warn = np.zeros(len(Y), bool)
    warn[1:6] = True          # from row 1 through the first event: lead 0.3 s
    warn[9:16] = True         # stands from row 9, before the second onset (15): lead 0.6 s
    assert np.allclose(ep.full_event_leads(Y, warn, T), [0.3, 0.6])
    warn = np.zeros(len(Y), bool)
    warn[2:20] = True         # one warning standing across both events: the second counts from the first's end (6)
    assert np.allclose(ep.full_event_leads(Y, warn, T), [0.2, 0.9])
    warn = np.zeros(len(Y), bool)
    warn[4] = True            # only at the onset: lead 0
    warn[13] = True           # drops before the onset: unwarned
    assert ep.full_event_leads(Y, warn, T) == [0.0, None]


def test_false_alarms_and_tail():
    warn = np.zeros(len(Y), bool)
    warn[[0, 10, 11]] = True  # two runs in clean/partial water without full ventilation
    warn[13:15] = True        # ends at the onset of event 2: a true alarm
    assert ep.false_alarms(Y, warn) == 2
    tail = ep.recovery_tail(Y)
    assert np.flatnonzero(tail).tolist() == [6, 7]          # partial after full, before clean water
    assert ep.partial_episode_starts(Y).tolist() == [2, 10, 14]


def test_groups_do_not_join_streams():
    y = np.array([1, 2, 2, 3, 2, 3, 1])
    g = np.array([0, 0, 0, 0, 1, 1, 1])
    warn = np.array([0, 1, 1, 1, 1, 1, 0], bool)
    # the second stream's event at row 5: its warning starts at row 4 (the stream's first row)
    assert np.allclose(ep.full_event_leads(y, warn, np.arange(7) * 0.1, g), [0.2, 0.1])


def test_score_and_threshold():
    pred = Y.copy()
    warn = np.isin(pred, (2, 3))
    s = ep.score(Y, pred, warn, T)
    assert s["full_events"] == 2 and s["warned"] == 2 and s["false_alarms"] == 0
    assert s["tail_recall_4"] == 1.0 and s["episode_starts"]["n"] == 3
    assert np.isclose(s["clean_minutes"], np.sum(Y == 1) * 0.1 / 60)
    p = np.where(np.isin(Y, (2, 3)), 0.9, 0.2)
    p[0] = 0.6                                  # one false alarm above 0.5, none above 0.65
    thr = ep.threshold_for_false_alarm_rate(Y, p, T, max_per_min=0.0, candidates=[0.5, 0.7, 0.95])
    assert thr["threshold"] == 0.7 and thr["warned_0_5s"] == 0.0
    none = ep.threshold_for_false_alarm_rate(Y, p, T, max_per_min=-1.0, candidates=[0.5, 0.7, 0.95])
    assert none["threshold"] == 0.95 and none["false_alarms_per_min"] == 0.0 and "note" in none   # what it scores
