// Session page: GoPro upload with tus-js-client (resumable, progress) and live job progress.
(function () {
  "use strict";
  const form = document.getElementById("gopro-upload");
  const sessionId = form.dataset.session;
  const input = document.getElementById("gopro-file");
  const bar = document.getElementById("upload-progress");
  const status = document.getElementById("upload-status");

  function uploadOne(file) {
    return new Promise(function (resolve, reject) {
      const upload = new tus.Upload(file, {
        endpoint: "/api/v1/uploads",
        chunkSize: 16 * 1024 * 1024,
        retryDelays: [0, 1000, 3000, 5000, 10000],
        metadata: { session_id: sessionId, filename: file.name },
        onProgress: function (sent, total) {
          bar.hidden = false;
          bar.value = total ? (100 * sent) / total : 100;
          status.textContent = file.name + ": " + Math.floor(bar.value) + " %";
        },
        onError: function (err) {
          const body = err.originalResponse ? err.originalResponse.getBody() : "";
          let reason = String(err);
          try { reason = JSON.parse(body).detail || reason; } catch (e) { /* not JSON */ }
          reject(new Error(file.name + ": " + reason));
        },
        onSuccess: function () { resolve(file.name); },
      });
      upload.findPreviousUploads().then(function (previous) {
        if (previous.length) upload.resumeFromPreviousUpload(previous[0]);
        upload.start();
      });
    });
  }

  form.addEventListener("submit", async function (event) {
    event.preventDefault();
    try {
      for (const file of input.files) await uploadOne(file);
      status.textContent = "uploaded";
      window.location.reload();
    } catch (err) {
      status.textContent = err.message;
      status.classList.add("error");
    }
  });

  async function refreshJobs() {
    const r = await fetch("/api/v1/sessions/" + sessionId, { credentials: "same-origin" });
    if (!r.ok) return;
    const s = await r.json();
    document.getElementById("status").textContent = s.status;
    const body = document.querySelector("#jobs tbody");
    body.replaceChildren(...s.jobs.map(function (j) {
      const tr = document.createElement("tr");
      tr.dataset.job = j.id;
      for (const text of [j.id, j.kind, j.state]) {
        const td = document.createElement("td");
        td.textContent = text;
        tr.appendChild(td);
      }
      tr.lastChild.className = "state " + j.state;
      const p = document.createElement("progress");
      p.max = 1; p.value = j.progress;
      const td = document.createElement("td");
      td.appendChild(p);
      tr.appendChild(td);
      const msg = document.createElement("td");
      msg.className = "message";
      msg.textContent = j.error || j.message;
      tr.appendChild(msg);
      const action = document.createElement("td");
      if (j.state === "queued" || j.state === "running") {
        const cancel = document.createElement("form");
        cancel.method = "post";
        cancel.action = "/jobs/" + j.id + "/cancel";
        cancel.className = "inline cancel-job";
        const back = document.createElement("input");
        back.type = "hidden"; back.name = "back"; back.value = "/sessions/" + sessionId;
        const button = document.createElement("button");
        button.type = "submit"; button.textContent = "Cancel";
        cancel.append(back, button);
        action.appendChild(cancel);
      }
      tr.appendChild(action);
      return tr;
    }));
  }
  setInterval(refreshJobs, 2000);
})();
