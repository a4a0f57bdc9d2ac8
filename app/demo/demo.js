// mmitf's live demo: the camera's frames as JPEG over WS /stream, the answers drawn on them.
// No build step and nothing from outside: served as it is by the service (app/http/demo.py).
// window.mmitfDemo is the page's state (read by tests/test_demo.py and handy in the console).
"use strict";

(() => {
  const BONES = JSON.parse(document.getElementById("bones").textContent);
  const MAX_SIDE = 640; // frames are sent at most this wide or tall
  const MAX_FPS = 30;
  const MAX_IN_FLIGHT = 2; // frames sent and not answered; more only adds lag
  const STALL_MS = 3000; // no answer for this long: count the frames in flight as lost
  const JPEG_QUALITY = 0.8;
  const COLOURS = ["#ff3b6b", "#2f9bff", "#ffb000", "#20c997", "#b36bff"];
  const TIMINGS = ["decode", "hands", "objects", "queue", "inference", "total"];

  const $ = (id) => document.getElementById(id);
  const view = $("view");
  const ctx = view.getContext("2d");
  const capture = document.createElement("canvas");
  const captureCtx = capture.getContext("2d");
  const video = document.createElement("video");
  video.muted = true;
  video.playsInline = true;
  video.setAttribute("playsinline", ""); // iOS Safari: play in the page, not full screen

  const state = {
    status: "idle",
    connected: false,
    sent: 0, // frames sent on this page
    answers: 0, // predictions received
    dropped: 0, // frames the service skipped (the newest frame wins)
    closes: [], // [code, reason] of each closed stream
    errors: [], // the service's error bodies, the newest first
    objects: [], // placed by clicking: {label, centroid: [x, y]} in the frame's pixels
    prediction: null, // the last answer
    selected: {}, // track id -> {index, label, probability}
    events: [], // the newest first
    frame: null, // [width, height] of the frames sent
    roundTripMs: null,
    fps: 0,
    drawn: 0, // overlays drawn on the canvas
  };
  window.mmitfDemo = state;

  let info = null;
  let media = null;
  let facing = "user";
  let ws = null;
  let retryMs = 500;
  let retryTimer = null;
  let inFlight = 0;
  let lastSend = 0;
  let lastAnswer = 0;
  let seq = 0; // the next frame's number on this connection (the service counts the same way)
  const sentAt = new Map();
  const answerTimes = [];

  // ---------------------------------------------------------------- status, key, service info

  function setStatus(kind, text) {
    state.status = kind;
    const el = $("status");
    el.dataset.state = kind;
    el.textContent = text;
  }

  const detector = () => Boolean(info && info.objects.detector);

  function apiKey() {
    return $("key").value.trim();
  }

  async function loadInfo() {
    const headers = apiKey() ? { "X-API-Key": apiKey() } : {};
    try {
      const res = await fetch("/info", { headers });
      if (!res.ok) {
        const body = await res.json().catch(() => ({}));
        const why = (body.error && body.error.message) || res.statusText;
        setStatus(res.status === 401 ? "key" : "error", `GET /info: ${res.status} ${why}`);
        return;
      }
      info = await res.json();
    } catch (err) {
      setStatus("error", `the service does not answer: ${err}`);
      return;
    }
    const select = $("model");
    const chosen = select.value;
    select.length = 1;
    select.options[0].textContent = `the service's default (${info.default_model})`;
    for (const name of Object.keys(info.models)) {
      select.add(new Option(name, name, false, name === chosen));
    }
  }

  // ---------------------------------------------------------------- camera

  async function startCamera() {
    if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
      setStatus("error", "this browser offers no camera to this page: open it over https:// " +
        "(or on localhost); a phone needs the service behind TLS");
      return;
    }
    stopCamera();
    setStatus("starting", "asking for the camera");
    try {
      media = await navigator.mediaDevices.getUserMedia({
        audio: false,
        video: { facingMode: facing, width: { ideal: 640 }, height: { ideal: 480 } },
      });
    } catch (err) {
      setStatus("error", `no camera: ${err.name}: ${err.message}`);
      return;
    }
    video.srcObject = media;
    await video.play().catch(() => {});
    $("start").textContent = "Stop camera";
    await loadInfo();
    connect();
  }

  function stopCamera() {
    if (media) media.getTracks().forEach((t) => t.stop());
    media = null;
    video.srcObject = null;
    $("start").textContent = "Start camera";
    disconnect();
  }

  // the frame's size: the camera's, scaled so its longer side is at most MAX_SIDE
  function fitFrame() {
    const w = video.videoWidth;
    const h = video.videoHeight;
    if (!w || !h) return false;
    const scale = Math.min(1, MAX_SIDE / Math.max(w, h));
    const fw = Math.round(w * scale);
    const fh = Math.round(h * scale);
    if (!state.frame || state.frame[0] !== fw || state.frame[1] !== fh) {
      if (state.frame) {
        // another camera: keep the objects where they were on the picture
        const [ow, oh] = state.frame;
        for (const o of state.objects) o.centroid = [o.centroid[0] * fw / ow, o.centroid[1] * fh / oh];
        sendObjects();
      }
      state.frame = [fw, fh];
      capture.width = view.width = fw;
      capture.height = view.height = fh;
    }
    return true;
  }

  // ---------------------------------------------------------------- the stream

  function connect() {
    disconnect();
    const url = new URL("/stream", location.href);
    url.protocol = location.protocol === "https:" ? "wss:" : "ws:";
    ws = new WebSocket(url);
    ws.binaryType = "arraybuffer";
    seq = 0;
    inFlight = 0;
    sentAt.clear();
    setStatus("connecting", "connecting to the service");
    ws.onopen = () => {
      if (apiKey()) ws.send(JSON.stringify({ type: "auth", key: apiKey() }));
      sendConfig();
      // with no detector the service needs objects: none yet still shows the hands
      if (state.objects.length || !detector()) sendObjects();
      state.connected = true;
      retryMs = 500;
      setStatus("live", "live");
    };
    ws.onmessage = (e) => {
      if (typeof e.data === "string") onMessage(JSON.parse(e.data));
    };
    ws.onclose = (e) => {
      const mine = e.target === ws;
      state.closes.push([e.code, e.reason]);
      if (!mine) return;
      state.connected = false;
      ws = null;
      if (e.code === 1008) {
        // a key is missing or wrong, or the stream broke a limit: a retry would meet the same
        setStatus("key", `the service closed the stream (1008): ${e.reason || "policy"}`);
        return;
      }
      if (!media) return;
      // 1001 / 1012: the service restarts; 1013: it holds as many streams as it takes
      setStatus("reconnecting", `stream closed (${e.code}${e.reason ? ": " + e.reason : ""}); ` +
        `reconnecting in ${(retryMs / 1000).toFixed(1)} s`);
      retryTimer = setTimeout(connect, retryMs);
      retryMs = Math.min(retryMs * 2, 10000);
    };
  }

  function disconnect() {
    clearTimeout(retryTimer);
    if (ws) {
      const old = ws;
      ws = null;
      old.close(1000, "the page closed the stream");
    }
    state.connected = false;
  }

  function send(message) {
    if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(message));
  }

  function sendConfig() {
    const model = $("model").value;
    send(model ? { type: "config", model } : { type: "config" });
  }

  function sendObjects() {
    send({ type: "objects", objects: state.objects.map((o) => ({ label: o.label, centroid: o.centroid })) });
  }

  function maybeSendFrame(now) {
    if (!ws || ws.readyState !== WebSocket.OPEN || video.readyState < 2 || !fitFrame()) return;
    if (inFlight > 0 && now - lastAnswer > STALL_MS && now - lastSend > STALL_MS) inFlight = 0;
    if (inFlight >= MAX_IN_FLIGHT || now - lastSend < 1000 / MAX_FPS) return;
    captureCtx.drawImage(video, 0, 0, capture.width, capture.height);
    const socket = ws;
    const n = seq++;
    inFlight += 1;
    lastSend = now;
    capture.toBlob((blob) => {
      if (blob && socket.readyState === WebSocket.OPEN) {
        sentAt.set(n, performance.now());
        socket.send(blob);
        state.sent += 1;
      } else {
        inFlight = Math.max(0, inFlight - 1);
      }
    }, "image/jpeg", JPEG_QUALITY);
  }

  function onMessage(msg) {
    const now = performance.now();
    lastAnswer = now;
    if (msg.type === "error") {
      state.errors.unshift(msg.error);
      state.errors.length = Math.min(state.errors.length, 20);
      if (msg.seq !== undefined) inFlight = Math.max(0, inFlight - 1);
      setStatus("warning", `${msg.error.code}: ${msg.error.message}`);
      return;
    }
    if (msg.type !== "prediction") return;
    inFlight = Math.max(0, inFlight - 1 - (msg.dropped || 0));
    state.dropped += msg.dropped || 0;
    state.answers += 1;
    state.prediction = msg;
    if (sentAt.has(msg.seq)) {
      state.roundTripMs = now - sentAt.get(msg.seq);
      for (const k of sentAt.keys()) if (k <= msg.seq) sentAt.delete(k);
    }
    answerTimes.push(now);
    while (answerTimes.length && now - answerTimes[0] > 1000) answerTimes.shift();
    state.fps = answerTimes.length;
    for (const ev of msg.events || []) onEvent(ev);
    if (state.status !== "live") setStatus("live", "live");
    renderPanel();
  }

  function onEvent(ev) {
    if (ev.event === "selected") {
      state.selected[ev.track] = { ...ev.object, probability: ev.probability };
    } else if (ev.event === "released") {
      delete state.selected[ev.track];
    }
    state.events.unshift(ev);
    state.events.length = Math.min(state.events.length, 50);
    const li = document.createElement("li");
    const what = ev.object ? (ev.object.label || `object ${ev.object.index}`) : "";
    li.textContent = ev.event === "selected"
      ? `${ev.handedness || "hand"} ${ev.track}: selected ${what} (${pct(ev.probability)}, held ${Math.round(ev.held_ms)} ms)`
      : `${ev.handedness || "hand"} ${ev.track}: released ${what} (${ev.reason})`;
    li.className = ev.event;
    const list = $("events");
    list.prepend(li);
    while (list.children.length > 20) list.lastChild.remove();
  }

  // ---------------------------------------------------------------- drawing

  const pct = (p) => `${Math.round(p * 100)} %`;
  const colour = (hand) => COLOURS[(hand.track ?? hand.index) % COLOURS.length];

  function objectsShown() {
    // the answer's objects (the detector's among them); the placed ones before the first answer
    const p = state.prediction;
    if (p && p.objects.length) return p.objects;
    return state.objects.map((o, index) => ({ index, label: o.label, centroid: o.centroid }));
  }

  function draw(now) {
    maybeSendFrame(now);
    if (video.readyState >= 2 && state.frame) {
      ctx.drawImage(video, 0, 0, view.width, view.height);
    } else {
      ctx.fillStyle = "#20232a";
      ctx.fillRect(0, 0, view.width, view.height);
    }
    const p = state.prediction;
    const hands = p ? p.hands : [];
    const scale = Math.max(view.width, view.height) / 640;
    const targets = new Map(); // object index -> the hand pointing at it
    for (const h of hands) if (h.target) targets.set(h.target.index, h);
    const selected = new Map();
    for (const [track, obj] of Object.entries(state.selected)) selected.set(obj.index, Number(track));

    for (const h of hands) {
      ctx.strokeStyle = colour(h);
      ctx.fillStyle = colour(h);
      ctx.lineWidth = 3 * scale;
      for (const [a, b] of BONES) {
        ctx.beginPath();
        ctx.moveTo(...h.landmarks[a]);
        ctx.lineTo(...h.landmarks[b]);
        ctx.stroke();
      }
      for (const [x, y] of h.landmarks) {
        ctx.beginPath();
        ctx.arc(x, y, 3.5 * scale, 0, 2 * Math.PI);
        ctx.fill();
      }
      if (h.target) {
        ctx.setLineDash([8 * scale, 6 * scale]);
        ctx.beginPath();
        ctx.moveTo(...h.landmarks[8]);
        ctx.lineTo(...h.target.centroid);
        ctx.stroke();
        ctx.setLineDash([]);
      }
    }

    ctx.font = `${Math.round(15 * scale)}px system-ui, sans-serif`;
    ctx.textBaseline = "middle";
    for (const o of objectsShown()) {
      const [x, y] = o.centroid;
      const hand = targets.get(o.index);
      ctx.beginPath();
      ctx.arc(x, y, 9 * scale, 0, 2 * Math.PI);
      ctx.fillStyle = hand ? colour(hand) : "rgba(255, 255, 255, 0.85)";
      ctx.fill();
      ctx.lineWidth = 2 * scale;
      ctx.strokeStyle = "#111";
      ctx.stroke();
      if (selected.has(o.index)) {
        ctx.beginPath();
        ctx.arc(x, y, 22 * scale, 0, 2 * Math.PI);
        ctx.lineWidth = 6 * scale;
        ctx.strokeStyle = "#39ff14";
        ctx.stroke();
      }
      const text = (o.label || `object ${o.index}`) + (selected.has(o.index) ? " ✔ selected" : "");
      ctx.lineWidth = 4 * scale;
      ctx.strokeStyle = "rgba(0, 0, 0, 0.8)";
      ctx.strokeText(text, x + 14 * scale, y);
      ctx.fillStyle = "#fff";
      ctx.fillText(text, x + 14 * scale, y);
    }
    if (p) state.drawn += 1;
    requestAnimationFrame(draw);
  }

  // ---------------------------------------------------------------- the panel

  function renderPanel() {
    const p = state.prediction;
    const box = $("hands");
    box.replaceChildren();
    if (!p || !p.hands.length) {
      const none = document.createElement("p");
      none.className = "none";
      none.textContent = "no hand seen";
      box.append(none);
    }
    for (const h of (p ? p.hands : [])) {
      const card = document.createElement("div");
      card.className = "hand";
      card.style.borderColor = colour(h);
      const title = document.createElement("h3");
      const sel = state.selected[h.track];
      title.textContent = `${h.handedness || "hand"} (track ${h.track}): ` +
        (h.target ? `points at ${h.target.label || "object " + h.target.index}` : "not pointing") +
        (sel ? `; selected ${sel.label || "object " + sel.index}` : "");
      card.append(title);
      const rows = [...h.ranking.slice(0, 5).map((r) => [r.label || `object ${r.index}`, r.probability]),
        ["not pointing", h.no_object_probability]];
      for (const [name, prob] of rows) {
        const row = document.createElement("div");
        row.className = "bar";
        const fill = document.createElement("span");
        fill.style.width = `${(prob * 100).toFixed(1)}%`;
        fill.style.background = colour(h);
        const label = document.createElement("label");
        label.textContent = `${name} ${pct(prob)}`;
        row.append(fill, label);
        card.append(row);
      }
      box.append(card);
    }
    const body = $("timings").tBodies[0];
    body.replaceChildren();
    const cells = TIMINGS.map((k) => [k, p ? p.timings_ms[k] : null]);
    cells.push(["round trip", state.roundTripMs], ["answers / s", state.fps]);
    for (const [k, v] of cells) {
      const tr = body.insertRow();
      tr.insertCell().textContent = k;
      tr.insertCell().textContent = v === null ? "" : (k === "answers / s" ? String(v) : v.toFixed(1));
    }
  }

  function renderObjects() {
    const list = $("objects");
    list.replaceChildren();
    state.objects.forEach((o, i) => {
      const li = document.createElement("li");
      li.textContent = `${o.label} (${Math.round(o.centroid[0])}, ${Math.round(o.centroid[1])}) `;
      const remove = document.createElement("button");
      remove.type = "button";
      remove.textContent = "remove";
      remove.onclick = () => {
        state.objects.splice(i, 1);
        objectsChanged();
      };
      li.append(remove);
      list.append(li);
    });
    $("label").placeholder = `object ${state.objects.length + 1}`;
  }

  function objectsChanged() {
    state.selected = {};
    state.prediction = null;
    renderObjects();
    if (!state.objects.length && detector()) {
      connect(); // no objects placed: a new stream lets the service's detector find them
    } else {
      sendObjects();
    }
  }

  // ---------------------------------------------------------------- input

  view.addEventListener("click", (e) => {
    if (!state.frame) return;
    const r = view.getBoundingClientRect();
    const x = (e.clientX - r.left) * view.width / r.width;
    const y = (e.clientY - r.top) * view.height / r.height;
    const most = info ? info.limits.max_objects : 50;
    if (state.objects.length >= most) {
      setStatus("warning", `at most ${most} objects (MMITF_MAX_OBJECTS)`);
      return;
    }
    const label = $("label").value.trim() || `object ${state.objects.length + 1}`;
    state.objects.push({ label, centroid: [x, y] });
    $("label").value = "";
    objectsChanged();
  });

  $("start").addEventListener("click", () => (media ? stopCamera() : startCamera()));
  $("flip").addEventListener("click", () => {
    facing = facing === "user" ? "environment" : "user";
    if (media) startCamera();
  });
  $("clear").addEventListener("click", () => {
    state.objects = [];
    objectsChanged();
  });
  $("model").addEventListener("change", sendConfig);
  $("keyform").addEventListener("submit", (e) => {
    e.preventDefault();
    $("key").dispatchEvent(new Event("change"));
  });
  $("key").addEventListener("change", () => {
    sessionStorage.setItem("mmitf-key", apiKey());
    loadInfo();
    if (media) connect();
  });

  // a key may come in the address (#key=...), kept for this tab only
  const fromHash = new URLSearchParams(location.hash.slice(1)).get("key");
  $("key").value = fromHash || sessionStorage.getItem("mmitf-key") || "";
  if (fromHash) history.replaceState(null, "", location.pathname);
  renderObjects();
  renderPanel();
  loadInfo();
  requestAnimationFrame(draw);
})();
