"""Issue 26, the trial summary in the inspector: in a real headless Chromium, the Trials tab's "Run trials" (2 seeds,
3 steps, a tiny random-init checkpoint, the real rope-hang simulator) on a demo session forks the demo as "Launch
rollout" does, shows the batch's progress, then the table (one row per seed), the success rate and the histogram
of final / initial, all the numbers of :meth:`app.service.Service.trials`; the demo keeps what it shipped with."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.testing import free_port, tiny_checkpoint, wait_until

pytestmark = [pytest.mark.browser, pytest.mark.skipif(not Path("/usr/bin/chromium").exists(), reason="needs Debian chromium")]


def _until(cond, timeout=120.0, what="condition"):
    return wait_until(cond, timeout=timeout, what=what)


def test_run_trials_in_the_page(tmp_path):
    import viser
    from playwright.sync_api import sync_playwright

    from app.screenshot import launch_chromium
    from app.service import Service
    from app.ui import InspectorUI

    tiny_checkpoint(tmp_path / "ck")
    svc = Service(tmp_path / "sessions", tmp_path / "ck")
    demo = svc.create_session("rope-hang", seed=4, goal_preset="hang", name="trials demo")["id"]
    svc.store.update_meta(demo, lambda m: m.update(demo=True, demo_order=0))
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    insp = InspectorUI(server, svc)
    try:
        with sync_playwright() as pw:
            ctx, _ = launch_chromium(pw, user_data_dir=str(tmp_path / "profile"), viewport=(1000, 900))
            page = ctx.pages[0] if ctx.pages else ctx.new_page()
            page.goto(f"http://127.0.0.1:{server.get_port()}/")
            cu = _until(lambda: next(iter(insp.clients.values()), None), what="client connect")
            _until(lambda: cu.sid == demo, what="the demo opens")
            cu.sl_steps.value = 3
            cu.cb_steer.value = False
            page.get_by_role("tab", name="Trials").click(timeout=90000)
            cu.sl_trials.value = 2
            page.get_by_role("button", name="Run trials").click()
            _until(lambda: cu.trial_batch is not None, what=f"the batch is submitted ({cu.md_status.content})")
            assert cu.sid != demo and svc.get_session(cu.sid)["forked_from"] == demo  # forked, as Launch rollout does
            table = page.locator("table.defwam-trials")
            _until(lambda: table.count() and table.locator("tr.defwam-trial").count() == 2, what="two trial rows in the page")
            _until(lambda: "2/2 done" in cu.md_trials.content, what="the batch is done")
            out = svc.trials(cu.sid, batch=cu.trial_batch)
            assert [r["seed"] for r in out["rows"]] == [4, 5] and out["summary"]["n"] == 2
            text = table.inner_text()
            for r in out["rows"]:
                assert r["rollout_id"] in text and f"{r['final_over_initial']:.3f}" in text
            s = out["summary"]
            rate = f"success rate {100 * s['success_rate']:.0f}% ({s['successes']}/2)"
            _until(lambda: rate in page.locator("body").inner_text(), what=f"'{rate}' in the page")
            assert cu.plot_trials.visible
            y = np.asarray(cu.plot_trials.data[1])
            assert y[1::2].sum() == sum(s["histogram"]["counts"]) == 2 - s["histogram"]["above"]
            meta = svc.get_session(demo)
            assert meta["demo"] and meta.get("rollouts", []) == [] and not any(j.spec.session_id == demo for j in svc.jobs.list())
            ctx.close()
    finally:
        server.stop()
        svc.shutdown(timeout=5)
